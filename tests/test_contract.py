"""The OpenAPI document is the contract: schemathesis (every check, every phase, a fixed seed
and a small bounded example count) against the real ``omniball serve`` on the simulated robot
finds no failure. ``make fuzz`` runs the same with many more cases (bench/fuzz_api.py)."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from tests.contract_run import run_fuzz
from tests.serverproc import ROOT, ServerProc, start_server

EXAMPLES = 4
SEED = 20261218


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    srv = start_server(tmp_path_factory.mktemp("contract"), timeout_s=120.0)
    try:
        yield srv
    finally:
        srv.stop()


def test_schemathesis_finds_no_failure(server: ServerProc) -> None:
    report = ROOT / "test-artifacts" / "contract"
    report.mkdir(parents=True, exist_ok=True)
    result = run_fuzz(server.base, examples=EXAMPLES, seed=SEED, report_dir=report)
    (report / "schemathesis.txt").write_text(result.output)
    operations = sum(
        len([m for m in item if m in ("get", "put", "post", "delete", "patch")])
        for item in httpx.get(server.base + "/openapi.json", timeout=120.0).json()["paths"].values()
    )
    assert result.tested == operations, result.output[-4000:]
    assert " generated, " in result.cases, result.output[-4000:]
    assert result.failures == {}, result.output[-12000:]
    assert result.returncode == 0, result.output[-12000:]


def test_every_route_documents_its_errors(server: ServerProc) -> None:
    """Statuses the access policy, a malformed body and a missing record give are in the
    document of each route that can give them, each with a JSON schema."""
    doc = httpx.get(server.base + "/openapi.json", timeout=120.0).json()
    for path, item in doc["paths"].items():
        for method, op in item.items():
            codes = set(op["responses"])
            assert {"401", "403", "421"} <= codes, (method, path, codes)
            if "requestBody" in op:
                assert {"400", "415", "422"} <= codes, (method, path, codes)
            if "{" in path:
                assert {"404", "422"} <= codes, (method, path, codes)
            if op.get("security"):  # the control lease
                assert "403" in codes, (method, path, codes)
            for code, resp in op["responses"].items():
                if code.startswith(("4", "2")) and code != "204":
                    assert resp.get("content"), (method, path, code)
