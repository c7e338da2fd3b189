"""The Kubernetes manifests and compose.yaml, parsed (no cluster or Docker engine runs here)
and checked against the service they run: probes on the routes the service has, a stop
sequence that fits in the grace period, CPU that matches the ONNX Runtime threads, and
settings that the service accepts."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import yaml

from service.settings import ENV_PREFIX, Settings

ROOT = Path(__file__).parents[2]
K8S = ROOT / "deploy" / "k8s"


def _load(name: str) -> dict:
    docs = [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
    assert len(docs) == 1, f"{name}: one object per file"
    return docs[0]


def _cpu(quantity: str) -> float:
    """A Kubernetes CPU quantity ("2", "1500m") in cores."""
    return int(quantity[:-1]) / 1000 if quantity.endswith("m") else float(quantity)


def _settings(env: dict[str, str]) -> Settings:
    """The service's settings from a manifest's env, validated as the service validates them;
    the image's ENV supplies what the manifest leaves out."""
    known = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    assert set(env) <= known, f"no such settings: {sorted(set(env) - known)}"
    return Settings(**{k[len(ENV_PREFIX):].lower(): v for k, v in env.items()})


@pytest.fixture(scope="module")
def deployment() -> dict:
    d = _load("deployment.yaml")
    assert (d["apiVersion"], d["kind"]) == ("apps/v1", "Deployment")
    return d


@pytest.fixture(scope="module")
def container(deployment) -> dict:
    (c,) = deployment["spec"]["template"]["spec"]["containers"]
    return c


@pytest.fixture(scope="module")
def settings(container, runtime_stage) -> Settings:
    image_env = {k: v for k, v in runtime_stage.env().items() if k.startswith(ENV_PREFIX)}
    pod_env = {e["name"]: e["value"] for e in container.get("env", []) if "value" in e}
    return _settings(image_env | pod_env)


def test_probes_use_the_service_routes_on_its_port(container, settings):
    (port,) = container["ports"]
    assert port["containerPort"] == settings.port
    readiness, liveness = container["readinessProbe"], container["livenessProbe"]
    assert readiness["httpGet"]["path"] == "/readyz"
    assert liveness["httpGet"]["path"] == "/healthz"
    for probe in (readiness, liveness):
        assert probe["httpGet"]["port"] in (port["name"], port["containerPort"])
    # Liveness must not restart a replica that is only busy: give it longer than readiness.
    assert liveness["periodSeconds"] * liveness["failureThreshold"] > readiness["periodSeconds"] * readiness["failureThreshold"]


def test_pre_stop_drain_and_grace_fit_in_the_termination_grace_period(deployment, container, settings):
    command = container["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep", command  # coreutils' sleep is in python:slim; there is no shell needed
    pre_stop = float(command[1])
    assert pre_stop >= 3, "give kube-proxy and ingresses a few seconds to drop the endpoint before SIGTERM"
    period = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    # The period counts from the start of preStop; the service then drains and lets
    # requests in flight finish (service/__main__.py).
    needed = pre_stop + settings.drain_seconds + math.ceil(settings.grace_seconds)
    assert needed <= period <= needed + 10, f"preStop {pre_stop} + drain + grace = {needed} s, period {period} s"


def test_cpu_matches_the_onnx_runtime_threads(container, settings):
    resources = container["resources"]
    assert settings.threads > 0, "set LLGD_THREADS: a CPU limit does not narrow the affinity mask that 0 (auto) reads"
    cores = settings.threads * settings.max_concurrency
    assert _cpu(resources["requests"]["cpu"]) == cores
    assert _cpu(resources["limits"]["cpu"]) == cores
    assert resources["requests"]["memory"] == resources["limits"]["memory"]  # Guaranteed QoS


def test_pod_runs_as_the_image_user_read_only(deployment, container, runtime_stage):
    pod = deployment["spec"]["template"]["spec"]["securityContext"]
    uid = runtime_stage.last("USER").args.split(":")[0]
    assert pod["runAsNonRoot"] is True and str(pod["runAsUser"]) == uid
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert container["securityContext"]["allowPrivilegeEscalation"] is False


def test_rollouts_keep_capacity(deployment):
    spec = deployment["spec"]
    assert spec["selector"]["matchLabels"].items() <= spec["template"]["metadata"]["labels"].items()
    assert spec["strategy"]["rollingUpdate"]["maxUnavailable"] == 0


def test_service_selects_the_pods_and_targets_their_port(deployment, container):
    service = _load("service.yaml")
    assert service["kind"] == "Service"
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert service["spec"]["selector"].items() <= labels.items()
    (port,) = service["spec"]["ports"]
    assert port["targetPort"] in (container["ports"][0]["name"], container["ports"][0]["containerPort"])


def test_autoscaler_scales_the_deployment_on_cpu(deployment, container):
    hpa = _load("hpa.yaml")
    assert (hpa["apiVersion"], hpa["kind"]) == ("autoscaling/v2", "HorizontalPodAutoscaler")
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", deployment["metadata"]["name"])
    assert 2 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and 0 < metric["resource"]["target"]["averageUtilization"] <= 100
    assert "cpu" in container["resources"]["requests"], "utilisation is measured against the CPU request"


def test_compose_runs_one_replica_with_the_image_health_check(runtime_stage):
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    (service,) = compose["services"].values()
    env = {k: str(v) for k, v in service["environment"].items()}
    image_env = {k: v for k, v in runtime_stage.env().items() if k.startswith(ENV_PREFIX)}
    settings = _settings(image_env | env)
    assert service["build"] == "." and service["ports"] == [f"{settings.port}:{settings.port}"]
    assert float(service["cpus"]) == settings.threads * settings.max_concurrency
    check = service["healthcheck"]
    assert check["test"] == ["CMD", *runtime_stage.last("HEALTHCHECK").exec_form()]
    seconds = int(re.fullmatch(r"(\d+)s", service["stop_grace_period"]).group(1))
    assert settings.drain_seconds + settings.grace_seconds <= seconds
