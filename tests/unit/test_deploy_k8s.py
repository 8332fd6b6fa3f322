"""deploy/k8s/ validated offline: every object against the Kubernetes schemas kubernetes-validate bundles
(strict: an unknown field is an error), then against the service it deploys (probe routes, settings,
drain time, the metric the HPA scales on)."""

from __future__ import annotations

import json
import re

import httpx
import pytest
import yaml
from kubernetes_validate import utils as k8s

from kneecast.cli import build_parser
from kneecast.service.auth import is_public
from kneecast.service.background import BackgroundServer
from kneecast.service.cli import settings_from_args
from kneecast.service.metrics import Metrics
from kneecast.service.settings import Settings
from tests.common import REPO

K8S = REPO / "deploy" / "k8s"
OLDEST_SUPPORTED = "1.29"  # the oldest Kubernetes minor still maintained by a major cloud when written


def objects() -> list[dict]:
    return [doc for path in sorted(K8S.glob("*.yaml")) for doc in yaml.safe_load_all(path.read_text()) if doc]


def of_kind(kind: str) -> dict:
    (found,) = [o for o in objects() if o["kind"] == kind]
    return found


@pytest.mark.parametrize("version", [OLDEST_SUPPORTED, k8s.latest_version()])
def test_every_object_valid_for_kubernetes(version):
    kinds = sorted(o["kind"] for o in objects())
    assert kinds == ["Deployment", "HorizontalPodAutoscaler", "PodDisruptionBudget", "Service"]
    for obj in objects():
        k8s.validate(obj, version, strict=True)  # raises ValidationError naming the field


def test_strict_validation_catches_a_typo():
    deployment = of_kind("Deployment")
    deployment["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {}
    with pytest.raises(k8s.ValidationError):
        k8s.validate(deployment, k8s.latest_version(), strict=True)


@pytest.fixture(scope="module")
def container() -> dict:
    (only,) = of_kind("Deployment")["spec"]["template"]["spec"]["containers"]
    return only


def served_settings(container: dict, monkeypatch) -> Settings:
    """The Settings the container's command and environment give: what `kneecast serve` would run with."""
    for env in container["env"]:
        monkeypatch.setenv(env["name"], env.get("value", "secret"))
    command = container["args"]
    assert command[:2] == ["kneecast", "serve"]
    return settings_from_args(build_parser().parse_args(command[1:]))


def test_container_runs_the_service_it_probes(container, monkeypatch):
    unknown = [e["name"] for e in container["env"] if e["name"].removeprefix("KNEECAST_").lower() not in Settings.model_fields]
    assert not unknown, f"not kneecast settings: {unknown}"
    settings = served_settings(container, monkeypatch)
    assert (settings.host, settings.port) == ("0.0.0.0", container["ports"][0]["containerPort"])
    assert settings.auth_token == "secret"  # the optional Secret given: probes must still pass
    settings = settings.model_copy(update={"model_repository": REPO / settings.model_repository, "warmup_runs": 1})
    with BackgroundServer(settings) as server:  # on 127.0.0.1 and a free port, else as the pod runs it
        for probe, path in [("readinessProbe", "/v2/health/ready"), ("livenessProbe", "/v2/health/live"), ("startupProbe", "/v2/health/live")]:
            http = container[probe]["httpGet"]
            assert http["path"] == path and is_public(path), probe
            assert http["port"] == container["ports"][0]["name"]
            assert httpx.get(server.url + path, timeout=10).status_code == 200, probe  # no token: probes carry none


def test_grace_period_covers_the_drain(container, monkeypatch):
    settings = served_settings(container, monkeypatch)
    spec = of_kind("Deployment")["spec"]["template"]["spec"]
    sleep_s = int(container["lifecycle"]["preStop"]["exec"]["command"][1])
    # preStop, then SIGTERM: sessions get shutdown_grace_s, then uvicorn gives HTTP shutdown_grace_s + 5 (service.uvicorn_server)
    drain_s = sleep_s + settings.shutdown_grace_s + (settings.shutdown_grace_s + 5)
    assert drain_s < spec["terminationGracePeriodSeconds"], drain_s


def test_cpu_and_scaling_target_match_the_two_core_figures(container):
    """A pod gets the 2 whole cores the committed sweep ran on, and the HPA keeps pods at 75 % of the
    2 sessions per core that every 2-vCPU machine measured so far held (docs/deploy.md, "Sizing"),
    which the committed sweep must not contradict."""
    sweep = json.loads((REPO / "docs" / "results" / "performance" / "sweep.json").read_text())
    assert sweep["provenance"]["cores"] == 2
    capacity = 2 * 2  # sessions per core x cores
    assert sweep["max_sessions_within_budget"] >= capacity
    assert "about 2 sessions per\ncore held everywhere" in (REPO / "docs" / "deploy.md").read_text()
    resources = container["resources"]
    assert resources["requests"] == resources["limits"] and resources["limits"]["cpu"] == "2"  # Guaranteed, whole cores
    (sessions,) = [m["pods"]["target"] for m in of_kind("HorizontalPodAutoscaler")["spec"]["metrics"] if m["type"] == "Pods"]
    assert float(sessions["averageValue"]) == 0.75 * capacity


def test_selectors_and_ports_agree():
    labels = of_kind("Deployment")["spec"]["template"]["metadata"]["labels"]
    service, pdb, hpa = of_kind("Service"), of_kind("PodDisruptionBudget"), of_kind("HorizontalPodAutoscaler")
    assert service["spec"]["selector"].items() <= labels.items()
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert hpa["spec"]["scaleTargetRef"]["name"] == of_kind("Deployment")["metadata"]["name"]
    (container,) = of_kind("Deployment")["spec"]["template"]["spec"]["containers"]
    assert service["spec"]["ports"][0]["targetPort"] in {p["name"] for p in container["ports"]}
    assert hpa["spec"]["minReplicas"] > pdb["spec"]["maxUnavailable"]  # a disruption never takes every pod


def test_hpa_metric_comes_from_the_adapter_rule_on_a_real_metric():
    (rule,) = yaml.safe_load((K8S / "prometheus-adapter" / "values.yaml").read_text())["rules"]["custom"]
    series = re.match(r"(\w+)\{", rule["seriesQuery"]).group(1)
    assert re.fullmatch(rule["name"]["matches"], series)
    exported = {family.name for family in Metrics().registry.collect()}
    assert series in exported  # the gauge the server really exports
    pods_metrics = [m["pods"]["metric"]["name"] for m in of_kind("HorizontalPodAutoscaler")["spec"]["metrics"] if m["type"] == "Pods"]
    assert pods_metrics == [rule["name"]["as"]]
    assert {"namespace", "pod"} <= set(rule["resources"]["overrides"])
