"""bench/bench_service.py runs end to end against a real server, and its --peer flag works against any
service with the same POST /detect (here: the tests' live server, a second instance of ours)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BENCH = [sys.executable, str(REPO / "bench" / "bench_service.py")]
QUICK = ["--clouds", "box", "--scenes", "1", "--reps", "1", "--batch-reps", "0", "--no-previous"]


@pytest.mark.slow
def test_peer_ratio_is_printed_for_both_request_kinds(live_server):
    run = subprocess.run([*BENCH, *QUICK, "--peer", live_server.url], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    for kind in ("scene", "plain"):
        line = re.search(rf"peer {re.escape(live_server.url)}, {kind}: .* peer / ours p50 ([0-9.]+)x", run.stdout)
        assert line, run.stdout
        assert float(line.group(1)) > 0
    for stage in ("network", "decode+NMS+widths", "collision", "encode + transfer", "round trip"):
        assert re.search(rf"^  {re.escape(stage)} +[0-9.]+ +[0-9.]+$", run.stdout, re.M), stage


def test_an_unreachable_peer_is_named_before_anything_runs():
    run = subprocess.run([*BENCH, *QUICK, "--peer", "http://127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "--peer http://127.0.0.1:9" in run.stderr and "POST /detect" in run.stderr
