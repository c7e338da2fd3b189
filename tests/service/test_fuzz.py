"""Schemathesis against the service's own OpenAPI document, over a real ``python -m service``
process: every operation it declares, with inputs generated from the schema (valid ones and
ones that break it), must never get a 5xx, and every answer must match the schema: status
codes, content types, headers and bodies (the error body included).

Bounded: a fixed number of examples per operation and mode (``EXAMPLES``), deterministic
generation (the same inputs on every run, so a failure reproduces), and a per-example
deadline. Not checked: that every schema-valid body is answered 200 (schemathesis'
``positive_data_acceptance``): a generated ``image`` is random bytes, a 400 by design.
JSON Schema's ``integer`` admits ``3.0``, and so does the API (tests/service/test_app.py
checks the two agree on 3, 3.0 and 3.5).
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from collections import Counter
from datetime import timedelta
from pathlib import Path

import httpx
import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis comes with the dev extra (make install)")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis import checks  # noqa: E402

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
EXAMPLES = 60  # per operation and generation mode


@pytest.fixture(scope="module")
def served(bundle_dir, tmp_path_factory):
    server = live.start(bundle_dir, tmp_path_factory.mktemp("fuzz"))
    yield server
    live.stop(server)
    errors = [line for line in server.access() if line["status"] >= 500 and line["route"] != "/readyz"]
    assert not errors, errors[:5]  # the server's own view: no 5xx was ever answered


@pytest.fixture(scope="module")
def api_schema(served):
    config = schemathesis.Config.from_dict({"generation": {"max-examples": EXAMPLES, "deterministic": True}})
    return schemathesis.openapi.from_url(served.url + "/openapi.json", config=config)


CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_headers_conformance,
    checks.response_schema_conformance,
    checks.negative_data_rejection,  # input the schema forbids is refused with a 4xx
]


def declared_operations() -> list[tuple[str, str, str]]:
    """(METHOD, path, mode) of every operation in the OpenAPI document, read from the app in
    process (building it loads no model), so that each gets its own test id. Negative
    cases (input the schema forbids) exist only where there is input: a body or parameters."""
    from service.app import create_app
    from service.settings import Settings

    doc = create_app(Settings(bundle_dir=Path("unused"))).openapi()
    out = []
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            has_input = "requestBody" in op or op.get("parameters")
            out += [(method.upper(), path, mode) for mode in (("positive", "negative") if has_input else ("positive",))]
    return out


def _as_text(value) -> str:
    return value if isinstance(value, str) else json.dumps(value) if isinstance(value, (dict, list, bool)) or value is None else str(value)


def _valid_as_sent(case, components: dict) -> bool:
    """Whether a "negative" case is in fact valid as the server receives it, so that no
    server could refuse it: form encoding writes a list of no items as no part and of one
    item as that item (schemathesis' negative ``steps: []`` arrives as no steps), and
    schemathesis' negation of the body's ``if``/``then``/``else`` (the sampler's bound on
    steps) can drop a field that only the ``if`` names, and a null part is sent as the text
    ``null`` (a prompt the server rightly takes). The body is checked as sent against
    the document's own schema."""
    import jsonschema_rs

    body = case.body
    if not isinstance(body, dict):
        return False
    name = "GraspMultipart" if case.media_type == "multipart/form-data" else "GraspJSON"
    if name == "GraspMultipart":  # every part is text on the wire, an object, list or null as its JSON
        absent = object()  # a list of no items (or of several: parts the server reads one of) is no field
        body = {k: (v[0] if len(v) == 1 else absent) if isinstance(v, list) else v for k, v in body.items()}
        body = {k: ("" if k == "image" else _as_text(v)) for k, v in body.items() if v is not absent}  # image: format binary
        # the integers' text is read as the integer it spells (service/bodies.py)
        body = {k: int(v.strip().split(".")[0]) if k in ("steps", "num_grasps", "seed")
                and re.fullmatch(r"\s*[+-]?[0-9]{1,40}(\.0*)?\s*", v) else v for k, v in body.items()}
    schema = dict(components[name]) | {"components": {"schemas": components}}
    return jsonschema_rs.validator_for(schema).is_valid(body)  # its $refs resolve in the bundled components


# schemathesis' own pytest plugin (``schema.parametrize``, ``from_fixture``) does not run
# under pytest 9, so its strategies are driven with Hypothesis directly: the same cases.
@pytest.mark.parametrize("method,path,mode", declared_operations())
def test_every_operation_against_its_schema(api_schema, served, method, path, mode):
    from hypothesis import given, reject

    from schemathesis import GenerationMode

    operation = api_schema[path][method]
    components = httpx.get(served.url + "/openapi.json").json()["components"]["schemas"]
    seen: list[tuple[int, str | None]] = []

    @given(case=operation.as_strategy(generation_mode=GenerationMode(mode)))
    @settings(max_examples=EXAMPLES, deadline=timedelta(seconds=10), derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def fuzz(case) -> None:
        if mode == "negative" and method == "POST" and _valid_as_sent(case, components):
            reject()  # not negative as sent: no server could tell
        response = case.call_and_validate(checks=CHECKS, timeout=30)
        seen.append((response.status_code, case.media_type))

    fuzz()
    print(f"\n{method} {path} {mode}: {len(seen)} cases, statuses {sorted(Counter(s for s, _ in seen).items())}, "
          f"bodies {sorted(Counter(str(m) for _, m in seen).items())}")
    assert seen and all(status < 500 for status, _ in seen)
    if (method, path, mode) == ("POST", "/grasp", "positive"):  # both declared bodies were sent
        assert {media for _, media in seen} >= {"multipart/form-data", "application/json"}, seen


def test_the_schema_declares_both_bodies_the_error_body_and_the_rules_it_can(api_schema, served):
    """What the fuzzing above relies on: the document it is generated from says all of it."""
    doc = httpx.get(served.url + "/openapi.json").json()
    op = doc["paths"]["/grasp"]["post"]
    content = op["requestBody"]["content"]
    assert set(content) == {"multipart/form-data", "application/json"}
    for status in ("400", "401", "413", "415", "422", "500", "503"):
        assert op["responses"][status]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    schemas = doc["components"]["schemas"]
    for media in content:
        body = schemas[content[media]["schema"]["$ref"].rsplit("/", 1)[1]]
        assert body["additionalProperties"] is False  # unknown fields are refused, and the schema says so
        assert body["if"]["properties"]["sampler"] == {"const": "ode"}  # steps' bound depends on the sampler
        assert body["else"]["properties"]["steps"]["maximum"] == 20
    assert schemas["GraspJSON"]["properties"]["image"]["contentEncoding"] == "base64"
    assert schemas["GraspMultipart"]["properties"]["image"]["format"] == "binary"
