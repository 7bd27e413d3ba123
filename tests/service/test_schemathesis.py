"""Property-based run against the app's own OpenAPI schema: no input yields a 5xx, and every
response matches the documented status codes, content types and schemas."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.settings import ServiceSettings
from tests.service.conftest import wait_ready, write_tiny_weights

# schemathesis needs the app when the module is collected; its checkpoint is written (and its
# models loaded) by the fixture below, before the first generated request.
_WEIGHTS = Path(tempfile.mkdtemp(prefix="imagine-schemathesis-")) / "tiny_inpaint.pt"
APP = create_app(
    ServiceSettings(weights=_WEIGHTS, require_weights=True, workers=2, queue=8, max_upload_mb=2)
)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _started() -> Iterator[None]:
    write_tiny_weights(_WEIGHTS)
    with TestClient(APP) as c:  # runs the lifespan once for the whole module
        wait_ready(c)
        yield
    _WEIGHTS.unlink(missing_ok=True)
    _WEIGHTS.parent.rmdir()


@schema.parametrize()
# derandomize: CI must not depend on which 30 examples a run happens to draw; new failure
# classes are found by raising max_examples locally.
@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
def test_api_never_5xx(case) -> None:
    case.call_and_validate(
        checks=[
            not_a_server_error,
            status_code_conformance,
            content_type_conformance,
            response_schema_conformance,
        ]
    )
