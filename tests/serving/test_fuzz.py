"""Property-based fuzzing of the API from its own OpenAPI (schemathesis), bounded: a fixed
seed, a fixed number of examples per operation, the subprocess under a timeout. No response may
be a 5xx, and every response must match its documented status, content type and schema. The
examples phase sends each served model's valid example body (the OpenAPI's), so the fuzzer
reaches the models; the coverage phase (boundary values of every field) is left out: it alone
took over a minute here."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from serving_server import pinned, running, settings_for

pytestmark = pytest.mark.slow
CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
          "response_schema_conformance")  # fmt: skip


def test_schemathesis_finds_no_5xx_and_no_schema_mismatch(world, tmp_path):
    names = [pinned(world, n) for n in ("lstm_12", "idm", "lstm_front")]
    schemathesis = os.path.join(os.path.dirname(sys.executable), "schemathesis")
    with running(settings_for(world, *names, max_sessions=50)) as url:
        r = subprocess.run(
            [schemathesis, "run", f"{url}/openapi.json", "--checks", ",".join(CHECKS),
             "--max-examples", "10", "--phases", "examples,fuzzing,stateful", "--seed", "1",
             "--suppress-health-check", "all", "--request-timeout", "60", "--workers", "1",
             "--no-shrink", "--report-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=300, cwd=tmp_path,
        )  # fmt: skip
    summary = r.stdout[-3000:]
    assert r.returncode == 0, summary
    assert "generated" in summary and "failures" not in summary.split("SUMMARY")[-1], summary
