"""docker/kubernetes.yaml: valid against Kubernetes' own schemas (kubernetes-validate, offline), and
in step with the image and the service it runs: probe paths, port, user, shutdown drain."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest
import yaml

kubernetes_validate = pytest.importorskip("kubernetes_validate", reason="kubernetes-validate (the dev extra)")

REPO = Path(__file__).resolve().parent.parent
MANIFEST = REPO / "docker" / "kubernetes.yaml"


def resources() -> dict[str, dict]:
    return {doc["kind"]: doc for doc in yaml.safe_load_all(MANIFEST.read_text())}


def test_manifest_passes_the_kubernetes_schemas_strictly():
    found = resources()
    assert set(found) == {"Deployment", "Service"}
    for resource in found.values():
        kubernetes_validate.validate(resource, kubernetes_validate.latest_version(), strict=True)
    # ... and the check can fail: a port that is not a number, a field Kubernetes does not know.
    broken = copy.deepcopy(found["Deployment"])
    container = broken["spec"]["template"]["spec"]["containers"][0]
    container["ports"][0]["containerPort"] = "eight thousand"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, kubernetes_validate.latest_version(), strict=True)
    container["ports"][0]["containerPort"] = 8000
    container["readinessProbe"]["httpGet"]["paht"] = "/v2/health/ready"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, kubernetes_validate.latest_version(), strict=True)


def test_manifest_matches_the_image_and_the_service():
    deployment, service = resources()["Deployment"], resources()["Service"]
    pod = deployment["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    # the port the image serves on and the user it runs as
    assert container["ports"][0]["containerPort"] == int(re.search(r"GDN_PORT=(\d+)", dockerfile).group(1))
    assert pod["spec"]["securityContext"]["runAsUser"] == int(re.search(r"--uid (\d+)", dockerfile).group(1))
    # the probes ask for the service's own health routes (openapi.json is the service's API)
    paths = json.loads((REPO / "openapi.json").read_text())["paths"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/v2/health/ready" in paths
    assert container["livenessProbe"]["httpGet"]["path"] == "/v2/health/live" in paths
    # the grace period covers the pre-stop wait and the service's drain (service/settings.py)
    from service.settings import Settings

    drain = Settings.model_fields["shutdown_timeout_s"].default
    pre_stop = container["lifecycle"]["preStop"]["sleep"]["seconds"]
    assert pod["spec"]["terminationGracePeriodSeconds"] > pre_stop + drain
    # the Service reaches these pods, on their named port
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    assert service["spec"]["ports"][0]["targetPort"] == container["ports"][0]["name"]
