"""`kneecast synth`: write the synthetic Camargo-layout benchmark (and optionally a figure of it)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("synth", help="write a synthetic gait tree in the Camargo layout (CSV form)",
                              description="Write ABxx/<date>/<mode>/<sensor>/<trial>.csv: EMG+goniometer at "
                                          "1 kHz, IMU at 200 Hz, every mode; same seed, identical files.")
    p.add_argument("out_dir", help="directory to write the tree into")
    p.add_argument("--subjects", type=int, default=2, help="number of subjects (default 2)")
    p.add_argument("--minutes", type=float, default=2.0, help="minutes of every mode per subject (default 2)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--plot", metavar="PNG", help="also draw a few strides of each mode into this PNG")
    p.set_defaults(handler=_synth)


def _synth(args: argparse.Namespace) -> int:
    import time

    from kneecast.gait.synth import write_camargo_tree

    if args.subjects < 1 or args.minutes <= 0:
        raise SystemExit("kneecast synth: --subjects must be >= 1 and --minutes > 0")
    start = time.perf_counter()
    files = write_camargo_tree(args.out_dir, args.subjects, args.minutes, args.seed)
    size = sum(f.stat().st_size for f in files) / 1e6
    print(f"wrote {len(files)} files ({size:.1f} MB) to {args.out_dir} in {time.perf_counter() - start:.1f} s")
    if args.plot:
        from kneecast.gait.plot import plot_synthetic

        plot_synthetic(args.plot, seed=args.seed)
        print(f"figure: {args.plot}")
    return 0
