"""The Kubernetes manifests (deploy/k8s/): rendered with `kubectl kustomize` as the README
says, validated offline against the Kubernetes API schemas (kubernetes-validate, strict:
an unknown field fails), and held to what the server does: the probes' paths answer as
they should, the container's arguments parse as `serve`'s, the pod's grace covers the
drain, the autoscaler's metric is one /metrics has (issue 35)."""

import os
import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from gesturestream.server.app import GestureServer
from gesturestream.server.cli import add_arguments, config_from_args
from gesturestream.server.config import ServerConfig
from tests.conftest import http_get

pytestmark = pytest.mark.system

ROOT = Path(__file__).parents[2]
K8S = ROOT / "deploy" / "k8s"
KUBERNETES_VERSIONS = ("1.27.0", "1.30.0", kubernetes_validate.latest_version())


def _render() -> list[dict]:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        if os.environ.get("GESTURESTREAM_REQUIRE_KUBECTL"):
            pytest.fail("kubectl is not installed (.ci/run installs Debian's kubernetes-client)")
        pytest.skip("kubectl is not installed (apt-get install kubernetes-client)")
    rendered = subprocess.run([kubectl, "kustomize", str(K8S)], capture_output=True, text=True, check=True).stdout
    return [document for document in yaml.safe_load_all(rendered) if document]


@pytest.fixture(scope="module")
def manifests() -> dict[str, dict]:
    return {document["kind"]: document for document in _render()}


def test_the_manifests_render_and_validate_against_the_kubernetes_schemas(manifests):
    assert set(manifests) == {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget"}
    for version in KUBERNETES_VERSIONS:
        for document in manifests.values():
            kubernetes_validate.validate(document, version, strict=True)
    # The check can fail: a misspelt field is refused.
    broken = yaml.safe_load(yaml.safe_dump(manifests["Deployment"]))
    broken["spec"]["template"]["spec"]["containers"][0]["readinessprobe"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, KUBERNETES_VERSIONS[-1], strict=True)
    assert manifests["Deployment"]["spec"]["template"]["spec"]["containers"][0]["image"] == "gesturestream:0.1.0"


def _container(manifests) -> dict:
    return manifests["Deployment"]["spec"]["template"]["spec"]["containers"][0]


def _serve_config(manifests) -> ServerConfig:
    import argparse

    args = _container(manifests)["args"]
    assert args[0] == "serve"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return config_from_args(parser.parse_args(args[1:]))


def test_the_pod_is_the_server_it_names(manifests):
    config = _serve_config(manifests)  # the container's arguments, parsed by serve's own parser
    defaults = ServerConfig()
    ports = {port["name"]: port["containerPort"] for port in _container(manifests)["ports"]}
    assert ports == {"websocket": defaults.ws_port, "tcp": defaults.tcp_port}
    assert config.host == "0.0.0.0"  # reachable from the Service
    # The pod's grace covers the drain and the end messages after it, with time to spare.
    grace_s = manifests["Deployment"]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace_s >= config.drain_grace_s + config.shutdown_grace_s + 10
    service_ports = {port["name"]: port["targetPort"] for port in manifests["Service"]["spec"]["ports"]}
    assert service_ports == {"websocket": "websocket", "tcp": "tcp"}
    selector = manifests["Deployment"]["spec"]["selector"]["matchLabels"]
    assert manifests["Service"]["spec"]["selector"] == selector
    assert manifests["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"] == selector
    assert manifests["Deployment"]["spec"]["template"]["metadata"]["labels"] == selector


async def test_the_probes_and_the_autoscalers_metric_are_what_the_server_answers(manifests):
    container = _container(manifests)
    max_sessions = _serve_config(manifests).max_sessions
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False, max_sessions=max_sessions))
    await instance.start()
    try:
        for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
            get = container[probe]["httpGet"]
            assert get["port"] == "websocket"
            assert (await http_get(instance.ws_port, get["path"])).startswith("HTTP/1.1 200"), probe
        assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
        # Draining: the readiness probe fails (the Service sends no new session), liveness holds.
        instance.draining.set()
        assert (await http_get(instance.ws_port, "/readyz")).startswith("HTTP/1.1 503")
        assert (await http_get(instance.ws_port, container["livenessProbe"]["httpGet"]["path"])).startswith("HTTP/1.1 200")
        metrics = (await http_get(instance.ws_port, "/metrics")).split("\r\n\r\n", 1)[1]
        annotations = manifests["Deployment"]["spec"]["template"]["metadata"]["annotations"]
        assert annotations["prometheus.io/path"] == "/metrics" and annotations["prometheus.io/port"] == "8765"
    finally:
        instance.draining.clear()
        await instance.stop()
    scaling = manifests["HorizontalPodAutoscaler"]["spec"]["metrics"]
    pods_metrics = [metric["pods"]["metric"]["name"] for metric in scaling if metric["type"] == "Pods"]
    assert pods_metrics and all(f"\n{name} " in metrics for name in pods_metrics)
    adapter = yaml.safe_load((K8S / "prometheus-adapter-values.yaml").read_text())
    served = {rule["name"]["as"] for rule in adapter["rules"]["custom"]}
    assert set(pods_metrics) <= served
