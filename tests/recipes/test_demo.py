"""``make demo``: scripted policies on every task, with their violations counted."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_demo_prints_violations_for_every_task():
    cmd = [sys.executable, str(ROOT / "recipes" / "demo_tasks.py"), "--episodes", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [
        line.split()
        for line in out.stdout.splitlines()
        if line.split()[:1] and line.split()[0] in ("reacher", "racecar", "ant")
    ]
    assert len(lines) == 6
    for row in lines:
        violating_steps = int(row[-4])
        if "heads" in row:
            assert violating_steps > 0
        else:
            assert violating_steps == 0
