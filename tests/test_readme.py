"""The README's Python example runs as written (extracted from README.md, run in a
fresh directory): the cyclic single support with a 5 cm clearance converges, and the
cyclic step it then solves writes a complete, converged results directory."""

import json
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example(tmp_path):
    text = README.read_text()
    m = re.search(r"## Python API\n\n```python\n(.*?)```", text, re.S)
    assert m, "README.md has no Python example under '## Python API'"
    (tmp_path / "example.py").write_text(m.group(1))
    out = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-2].startswith("True converged"), lines[-2]
    summary = json.loads((tmp_path / "results" / "cyclic" / "summary.json").read_text())
    assert summary["success"], [p["message"] for p in summary["phases"] if not p["converged"]]
    assert summary["config"]["clearance"]["height_m"] == 0.05
