"""`kneecast loadtest --replicas 3`: three real `kneecast serve` replicas behind a real HAProxy
(deploy/haproxy/haproxy.cfg), six reconnecting real-time sessions, one replica killed with SIGKILL
mid-run. Skips only when HAProxy is not installed (`make system-packages`, which `make test` runs).

Checks the issue's goals: the balancer spread the sessions (least connections: 2 per replica), the
surviving replicas' sessions lost nothing and never reconnected, the killed replica's clients
reconnected through the balancer and got their next forecast within 1 s of the kill, without
warming (their replayed window filled the new replica's buffer)."""

from __future__ import annotations

import json

import pytest

from kneecast.cli import main as kneecast
from kneecast.loadtest.replicas import HAPROXY_CONFIG, haproxy_config, haproxy_missing
from tests.common import MODELS, require_models



def test_three_replicas_one_killed_the_others_lose_nothing_and_its_clients_resume(tmp_path):
    if (why := haproxy_missing()) is not None:
        pytest.skip(why)
    require_models()
    assert kneecast(["loadtest", "--replicas", "3", "--sessions", "6", "--duration", "6", "--kill-at", "3",
                     "--out", str(tmp_path),
                     "--server-args", f"--model-repository {MODELS} --warmup-runs 1 --inference-workers 1"]) == 0
    result = json.loads((tmp_path / "replicas.json").read_text())
    assert result["sessions_per_replica_before"] == [2, 2, 2]
    killed = result["killed_replica"]
    after = result["sessions_per_replica_after"]
    assert after[killed - 1] is None and sum(n for n in after if n is not None) == 6  # all moved to the two others
    survivors, moved = result["survivors"], result["moved"]
    assert (survivors["sessions"], moved["sessions"]) == (4, 2)
    assert survivors["lost"] == 0 and survivors["errors"] == {} and survivors["forecast"] > 0
    assert len(result["moved_reconnects"]) == 2 and all(r["replayed_frames"] >= 128 for r in result["moved_reconnects"])
    assert result["moved_max_resume_s"] is not None and result["moved_max_resume_s"] <= 1.0
    assert result["moved_warming_after_reconnect"] == 0 and moved["errors"] == {}
    assert "Goals met: yes" in (tmp_path / "replicas.md").read_text()
    assert (tmp_path / "replicas.png").stat().st_size > 10_000


def test_haproxy_config_gets_the_run_s_ports_and_keeps_the_rest():
    template = HAPROXY_CONFIG.read_text()
    config = haproxy_config(template, 9000, [9101, 9102])
    assert "bind 127.0.0.1:9000" in config and "127.0.0.1:8000" not in config
    assert [line.split()[1:3] for line in config.splitlines() if line.strip().startswith("server ")] == [
        ["replica1", "127.0.0.1:9101"], ["replica2", "127.0.0.1:9102"]]
    assert "balance leastconn" in config and "option httpchk GET /v2/health/ready" in config
    with pytest.raises(ValueError, match="no `server` line"):
        haproxy_config("frontend x\n    bind :1\n", 9000, [9101])
