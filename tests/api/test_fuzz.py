"""A bounded fuzz run over the OpenAPI schema: random values of the right and wrong types for
every parameter and form field of every operation (non-finite penalties among them); the server
must never answer 5xx, errors are problem+json, and every JSON it answers (and the metadata.json
of a match's ZIP) parses with a strict parser: no NaN or Infinity."""

import io
import json
import zipfile

import imagecodecs
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from benchmarks.server_process import Server

_PNG = imagecodecs.png_encode(np.random.default_rng(1).integers(0, 255, (40, 48), dtype=np.uint8))
_scalar = st.one_of(
    st.none(),
    st.integers(-(10**7), 10**7),
    st.text(max_size=24),
    st.sampled_from(["", "0", "-1", "ncc", "msaff", "mlp", "../x", "zip", "npz", "1e9"]),
)
_blob = st.one_of(st.just(_PNG), st.just(_PNG), st.none(), st.binary(max_size=300), st.just(_PNG[:60]), st.just(b""))
#: mostly valid values for the fields we know, so that fuzzing reaches past the first check
_VALID = {
    "disp_min": st.integers(-20, 0),
    "disp_max": st.integers(0, 20),
    "model": st.sampled_from(["ncc", "msaff"]),
    "similarity": st.sampled_from(["cosine", "mlp"]),
    "precision": st.sampled_from(["fp32", "int8"]),
    "levels": st.integers(1, 2),
    "learned_levels": st.sampled_from(["0", "0,1", "1"]),
    "p1": st.one_of(st.floats(0.05, 2.0), st.sampled_from(["inf", "nan", "-inf", "1e400"])),
    "p2": st.one_of(st.floats(0.1, 4.0), st.sampled_from(["inf", "nan", "1e400"])),
    "p2_mode": st.sampled_from(["adaptive", "constant"]),
    "format": st.sampled_from(["zip", "npz"]),
    "limit": st.integers(1, 50),
    "offset": st.integers(0, 50),
    "status": st.sampled_from(["accepted", "running", "successful", "failed", "dismissed"]),
}


def strict_loads(text: str):
    """``json.loads`` that refuses NaN and Infinity, as strict parsers do."""

    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def _field(name: str):
    if name not in _VALID:
        return _scalar
    # the schema's optional fields are mostly left out, as clients do, else mostly valid
    return st.one_of(st.none(), st.none(), _VALID[name], _VALID[name], _scalar)


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    (root / "inputs").mkdir()
    # no deadline is the subject here: the sync time limit and the client's wait are far above
    # any match of these 40 x 48 pairs, so that a loaded machine reads as slow, not as a 503
    srv = Server(
        root / "data", input_root=root / "inputs", queue_size=4, sync_max_pixels=10_000, sync_timeout_s=3600
    ).start()
    with srv.client() as c:
        schema = c.get("/openapi.json").json()
    srv.operations = _operations(schema)
    yield srv
    srv.stop()


def _operations(schema: dict) -> list[dict]:
    ops = []
    comps = schema.get("components", {}).get("schemas", {})
    for path, item in schema["paths"].items():
        for method, op in item.items():
            params = [p for p in op.get("parameters", [])]
            form = {}
            body = op.get("requestBody", {}).get("content", {})
            for media in body.values():
                ref = media["schema"].get("$ref", "")
                body_schema = comps.get(ref.rsplit("/", 1)[-1], {})
                props = dict(body_schema.get("properties", {}))
                for part in body_schema.get("allOf", []):  # the request schema's form model
                    props.update(comps.get(part.get("$ref", "").rsplit("/", 1)[-1], {}).get("properties", {}))
                for name, prop in props.items():
                    text = str(prop)
                    form[name] = "binary" in text or "contentMediaType" in text
            ops.append({"path": path, "method": method.upper(), "params": params, "form": form})
    return ops


def _request(op: dict):
    path_params = {
        p["name"]: st.one_of(
            st.text(alphabet="abcdef0123456789-", min_size=1, max_size=32),
            st.sampled_from(["disparity.tif", "bundle.zip", "..", "%2e%2e"]),
        )
        for p in op["params"]
        if p["in"] == "path"
    }
    query = {p["name"]: _field(p["name"]) for p in op["params"] if p["in"] == "query"}
    headers = {
        p["name"]: st.one_of(st.none(), st.text(alphabet="abcdefXYZ0123456789-", max_size=40))
        for p in op["params"]
        if p["in"] == "header"
    }
    files = {
        n: (st.one_of(st.none(), st.none(), st.none(), _blob) if "mask" in n else _blob)
        for n, is_file in op["form"].items()
        if is_file
    }
    data = {
        n: (st.one_of(st.none(), st.none(), st.none(), _scalar) if n.endswith("_path") else _field(n))
        for n, is_file in op["form"].items()
        if not is_file
    }
    return st.fixed_dictionaries(
        {
            "path": st.fixed_dictionaries(path_params),
            "query": st.fixed_dictionaries(query),
            "headers": st.fixed_dictionaries(headers),
            "files": st.fixed_dictionaries(files),
            "data": st.fixed_dictionaries(data),
        }
    )


def test_fuzz_openapi_no_5xx(fuzz_server):
    ops = fuzz_server.operations
    assert {op["path"] for op in ops} >= {"/v1/match", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/models", "/healthz"}
    client = fuzz_server.client(timeout=3600)
    seen = {"statuses": set()}

    @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(st.sampled_from(ops).flatmap(lambda op: st.tuples(st.just(op), _request(op))))
    def run(case):
        op, req = case
        url = op["path"]
        for name, value in req["path"].items():
            url = url.replace("{" + name + "}", value)
        query = {k: str(v) for k, v in req["query"].items() if v is not None}
        headers = {k: v for k, v in req["headers"].items() if v}
        files = {k: (k + ".png", v) for k, v in req["files"].items() if v is not None}
        data = {k: str(v) for k, v in req["data"].items() if v is not None}
        kwargs = {}
        if op["method"] in ("POST", "PUT", "PATCH"):
            kwargs = {"files": files or None, "data": data or None}
        r = client.request(op["method"], url, params=query, headers=headers, **kwargs)
        seen["statuses"].add(r.status_code)
        seen.setdefault("by_op", {}).setdefault(op["method"] + " " + op["path"], set()).add(r.status_code)
        assert r.status_code < 500, (op["method"], url, query, data, list(files), r.status_code, r.text[:500])
        if r.status_code >= 400:
            assert r.headers["content-type"].startswith("application/problem+json"), r.text[:200]
        # every JSON the service writes parses strictly: no NaN or Infinity
        if "json" in r.headers.get("content-type", ""):
            strict_loads(r.text)
        elif r.headers.get("content-type") == "application/zip":
            strict_loads(zipfile.ZipFile(io.BytesIO(r.content)).read("metadata.json").decode())
            seen["zips"] = seen.get("zips", 0) + 1

    # one well-formed match and one job among the random ones, so the checks below never depend on luck
    valid = {
        "path": {},
        "query": {},
        "headers": {},
        "files": {"left": _PNG, "right": _PNG},
        "data": {"disp_min": -4, "disp_max": 4},
    }
    for path in ("/v1/jobs", "/v1/match"):
        op = next(op for op in ops if op["method"] == "POST" and op["path"] == path)
        run = example((op, valid))(run)
    run()
    client.close()
    print(seen["by_op"])
    assert {200, 422} <= seen["by_op"]["POST /v1/match"] and 202 in seen["by_op"]["POST /v1/jobs"]
    assert seen.get("zips", 0) >= 1  # a metadata.json was parsed strictly
    assert any(s >= 400 for s in seen["statuses"]) and any(s < 300 for s in seen["statuses"])
