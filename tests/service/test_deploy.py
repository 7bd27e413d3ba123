"""The deployment files (``docker/compose.yaml``, ``docker/nginx.conf``, ``docker/k8s/``):
valid by their schemas, checked offline, and consistent with the service they deploy.

No container engine or cluster runs here. The compose file is checked against the
compose-spec JSON schema that ``check-jsonschema`` vendors, the Kubernetes manifests against
the OpenAPI-derived schemas that ``kubernetes-validate`` bundles (strict: unknown fields are
errors), both without network. The rest are facts that a schema cannot see: probe paths that
are real routes, ports that agree with the Dockerfile, setting names that are real
``ServiceSettings`` fields, balancer limits that let through what a replica accepts.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import kubernetes_validate  # type: ignore[import-untyped]
import pytest
import yaml  # type: ignore[import-untyped]

from service.app import create_app
from service.request import FILE_FIELDS
from service.settings import ENV_PREFIX, ServiceSettings

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
K8S = DOCKER / "k8s"
COMPOSE = DOCKER / "compose.yaml"
NGINX = DOCKER / "nginx.conf"
DOCKERFILE = DOCKER / "Dockerfile"
# The oldest Kubernetes the manifests must apply to, and the newest kubernetes-validate knows.
K8S_VERSIONS = ("1.28.0", kubernetes_validate.latest_version())


def _load(path: Path) -> dict[str, Any]:
    doc = yaml.safe_load(path.read_text())
    assert isinstance(doc, dict), path
    return doc


def _manifests() -> dict[str, dict[str, Any]]:
    """kind -> the one resource of that kind in docker/k8s (one resource per file)."""
    out: dict[str, dict[str, Any]] = {}
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        docs = [d for d in yaml.safe_load_all(path.read_text()) if d]
        assert len(docs) == 1, f"{path.name}: one resource per file"
        assert docs[0]["kind"] not in out, f"{path.name}: a second {docs[0]['kind']}"
        out[docs[0]["kind"]] = docs[0]
    return out


def _settings(env: dict[str, str]) -> ServiceSettings:
    """The settings a replica configured by ``env`` (IMAGINE_* -> value) starts with."""
    assert all(k.startswith(ENV_PREFIX) for k in env), sorted(env)
    return ServiceSettings.model_validate(
        {k.removeprefix(ENV_PREFIX).lower(): v for k, v in env.items()}
    )


def _routes() -> set[str]:
    """The app's GET routes, from its OpenAPI document (the app is built, not started)."""
    paths = create_app(ServiceSettings(warmup=False)).openapi()["paths"]
    return {path for path, ops in paths.items() if "get" in ops}


def _nginx(text: str, directive: str) -> list[str]:
    """The arguments of every ``directive ...;`` in nginx config ``text`` (comments dropped)."""
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    return [m.strip() for m in re.findall(rf"(?m)^\s*{directive}\s+([^;{{}}]*);", body)]


def _nginx_size_mb(value: str) -> float:
    units = {"": 1 / (1024 * 1024), "k": 1 / 1024, "m": 1.0, "g": 1024.0}
    m = re.fullmatch(r"(\d+)([kmg]?)", value.lower())
    assert m, value
    return int(m.group(1)) * units[m.group(2)]


def _nginx_seconds(value: str) -> float:
    m = re.fullmatch(r"(\d+)(ms|s|m)?", value)
    assert m, value
    return int(m.group(1)) * {"ms": 1e-3, "s": 1.0, "m": 60.0, None: 1.0}[m.group(2)]


def _dockerfile_port() -> int:
    (port,) = re.findall(r"(?m)^EXPOSE\s+(\d+)", DOCKERFILE.read_text())
    return int(port)


# -- schemas ---------------------------------------------------------------------------------


def _check_compose(path: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec"]
    return subprocess.run([*cmd, str(path)], capture_output=True, text=True, timeout=120)


def test_compose_file_is_valid_by_the_compose_spec(tmp_path: Path) -> None:
    result = _check_compose(COMPOSE)
    assert result.returncode == 0, result.stdout + result.stderr
    # The checker does reject a mistake (a misspelt key) in the same file.
    broken = tmp_path / "compose.yaml"
    broken.write_text(COMPOSE.read_text().replace("    healthcheck:", "    health_check:", 1))
    result = _check_compose(broken)
    assert result.returncode == 1 and "health_check" in result.stdout, result.stdout


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_k8s_manifests_are_valid_by_the_kubernetes_schemas(version: str) -> None:
    manifests = _manifests()
    assert set(manifests) == {
        "ConfigMap", "Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
    }  # fmt: skip
    for doc in manifests.values():
        kubernetes_validate.validate(doc, version, strict=True)
    # Strict: a misspelt field is an error, not ignored.
    probe = manifests["Deployment"]["spec"]["template"]["spec"]["containers"][0]["startupProbe"]
    probe["periodSecond"] = probe.pop("periodSeconds")
    with pytest.raises(kubernetes_validate.ValidationError, match="periodSecond"):
        kubernetes_validate.validate(manifests["Deployment"], version, strict=True)


def test_kustomization_applies_every_manifest() -> None:
    kust = _load(K8S / "kustomization.yaml")
    assert kust["kind"] == "Kustomization"
    files = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert sorted(kust["resources"]) == sorted(files)
    (image,) = kust["images"]
    container = _manifests()["Deployment"]["spec"]["template"]["spec"]["containers"][0]
    assert container["image"].split(":")[0] == image["name"]


# -- facts the schemas cannot see ------------------------------------------------------------


def test_k8s_manifests_agree_with_the_service() -> None:
    m = _manifests()
    config, deploy, svc, hpa, pdb = (
        m[k]
        for k in ("ConfigMap", "Deployment", "Service", "HorizontalPodAutoscaler",
                  "PodDisruptionBudget")
    )  # fmt: skip
    settings = _settings(config["data"])
    # Every IMAGINE_* named anywhere (commented-out examples too) is a real setting, or the
    # weights folder (perception.weights_dir, not a ServiceSettings field).
    named = {
        n.lower()
        for p in K8S.glob("*.yaml")
        for n in re.findall(r"IMAGINE_([A-Z_]+)", p.read_text())
    }
    assert named - {"weights_dir"} <= set(ServiceSettings.model_fields)

    pod = deploy["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    routes = _routes()
    probes = {
        k: container[k]["httpGet"] for k in ("startupProbe", "livenessProbe", "readinessProbe")
    }
    assert probes["livenessProbe"]["path"] == "/healthz"
    assert probes["readinessProbe"]["path"] == probes["startupProbe"]["path"] == "/readyz"
    assert {p["path"] for p in probes.values()} <= routes
    (port,) = container["ports"]
    assert port["containerPort"] == settings.port == _dockerfile_port()
    assert {p["port"] for p in probes.values()} == {port["name"]}
    assert pod["metadata"]["annotations"]["prometheus.io/port"] == str(settings.port)
    assert pod["metadata"]["annotations"]["prometheus.io/path"] in routes
    assert container["envFrom"][0]["configMapRef"]["name"] == config["metadata"]["name"]
    # The startup probe allows at least a minute for the models to load.
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 60

    # One core per plan worker, requested and limited alike (the HPA's utilisation base).
    res = container["resources"]
    assert res["requests"]["cpu"] == res["limits"]["cpu"] == str(settings.workers)
    assert settings.torch_threads == 1
    # The HPA owns the replica count; it scales this Deployment on CPU.
    assert "replicas" not in deploy["spec"]
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["apiVersion"], target["kind"], target["name"]) == (
        deploy["apiVersion"], deploy["kind"], deploy["metadata"]["name"],
    )  # fmt: skip
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    assert pdb["spec"]["minAvailable"] < hpa["spec"]["minReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu"
    assert 0 < metric["resource"]["target"]["averageUtilization"] <= 100
    # The Service and the PDB select exactly these pods, on the container's named port.
    labels = pod["metadata"]["labels"]
    assert deploy["spec"]["selector"]["matchLabels"] == labels
    assert svc["spec"]["selector"] == labels == pdb["spec"]["selector"]["matchLabels"]
    assert svc["spec"]["ports"][0]["targetPort"] == port["name"]
    # A terminating pod has time for its preStop pause and a request at its deadline.
    pre_stop = int(container["lifecycle"]["preStop"]["exec"]["command"][-1])
    grace = pod["spec"]["terminationGracePeriodSeconds"]
    assert grace > pre_stop + settings.request_timeout_s


def test_compose_file_agrees_with_the_service() -> None:
    compose = _load(COMPOSE)
    imagine, lb = compose["services"]["imagine"], compose["services"]["lb"]
    env = imagine["environment"]
    settings = _settings(env)
    assert settings.port == _dockerfile_port() and settings.host == "0.0.0.0"
    # Built from the repository's Dockerfile; the same image name the manifests use.
    build = (COMPOSE.parent / imagine["build"]["context"]).resolve()
    assert build == ROOT and (build / imagine["build"]["dockerfile"]).resolve() == DOCKERFILE
    k8s_image = _manifests()["Deployment"]["spec"]["template"]["spec"]["containers"][0]["image"]
    assert imagine["image"] == k8s_image
    # N > 1 replicas by default, each with one core per plan worker.
    deploy = imagine["deploy"]
    assert deploy["replicas"] >= 2
    assert float(deploy["resources"]["limits"]["cpus"]) == settings.workers
    # The health check asks a real route on the replica's own port; the balancer waits for it.
    test = " ".join(imagine["healthcheck"]["test"])
    (url,) = re.findall(r"http://127\.0\.0\.1:(\d+)(/\w+)", test)
    assert int(url[0]) == settings.port and url[1] == "/readyz" and url[1] in _routes()
    assert lb["depends_on"]["imagine"]["condition"] == "service_healthy"
    # The replicas are reached only through the balancer.
    assert "ports" not in imagine and imagine["expose"] == [str(settings.port)]
    (mount,) = lb["volumes"]
    src, dst, mode = mount.split(":")
    assert (COMPOSE.parent / src).resolve() == NGINX and dst.startswith("/etc/nginx/conf.d/")
    assert mode == "ro"
    (published,) = lb["ports"]
    (listen,) = _nginx(NGINX.read_text(), "listen")
    assert published.rsplit(":", 1)[1] == listen


def test_nginx_lets_through_what_a_replica_accepts() -> None:
    text = NGINX.read_text()
    settings = _settings(_load(COMPOSE)["services"]["imagine"]["environment"])
    # The body limit is the service's own (service.app: UploadLimit), so oversized files get
    # the service's JSON 413 naming the field rather than nginx's HTML page.
    (body,) = _nginx(text, "client_max_body_size")
    assert _nginx_size_mb(body) == len(FILE_FIELDS) * settings.max_upload_mb + 1
    # The balancer waits longer than the service's deadline, so the client gets its 504.
    for name in ("proxy_read_timeout", "proxy_send_timeout"):
        (value,) = _nginx(text, name)
        assert _nginx_seconds(value) > settings.request_timeout_s, name
    # Every replica behind the service name, on the replica's port, found via Docker's DNS.
    (server,) = _nginx(text, "server")
    host, *params = server.split()
    assert host == f"imagine:{settings.port}" and "resolve" in params
    assert _nginx(text, "resolver")[0].split()[0] == "127.0.0.11"
    # A full replica's 503 goes to the next replica; the service's 504 does not.
    (retry,) = _nginx(text, "proxy_next_upstream")
    assert {"http_503", "non_idempotent"} <= set(retry.split()) and "http_504" not in retry
    assert _nginx(text, "proxy_pass") == ["http://imagine"]


@pytest.mark.skipif(
    shutil.which("nginx") is None, reason="no nginx binary (apt-get install nginx-light)"
)
def test_nginx_conf_is_accepted_by_nginx(tmp_path: Path) -> None:
    """``nginx -t`` on the snippet with the replicas as local addresses (what bench/load.py
    runs; `resolve` in an upstream needs nginx >= 1.27.3, Debian 12 has 1.22)."""
    conf = NGINX.read_text().replace(
        "server imagine:8000 resolve max_fails=0;",
        "server 127.0.0.1:8001 max_fails=0; server 127.0.0.1:8002 max_fails=0;",
    )
    assert conf != NGINX.read_text()
    (tmp_path / "imagine.conf").write_text(conf)
    main = tmp_path / "nginx.conf"
    main.write_text(
        f"pid {tmp_path}/nginx.pid;\nerror_log stderr;\nevents {{}}\n"
        f"http {{ access_log off; include {tmp_path}/imagine.conf; }}\n"
    )
    result = subprocess.run(
        ["nginx", "-t", "-p", str(tmp_path), "-c", str(main), "-e", "stderr"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    # nginx itself rejects what the test substitutes away: the check is not vacuous.
    (tmp_path / "imagine.conf").write_text(conf.replace("least_conn;", "least_conns;"))
    result = subprocess.run(
        ["nginx", "-t", "-p", str(tmp_path), "-c", str(main), "-e", "stderr"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode != 0 and "least_conns" in result.stderr
