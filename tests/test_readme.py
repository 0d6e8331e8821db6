"""The README's Python example runs as written, on the file the README says how to get."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from ipfn_fast import cli
from ipfn_fast.io import read_points

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(tmp_path, monkeypatch):
    text = README.read_text()
    section = text[text.index("## Python"):text.index("## Command line")]
    command = re.search(r"`(ipfn-fast denoise --example [^`]+)`", section).group(1)
    code = re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)
    monkeypatch.chdir(tmp_path)
    assert cli.main([*command.split()[1:], "--no-progress"]) == 0
    # Running the documentation is the point of this test.
    exec(compile(code.replace("progress=True", "progress=False"), "README.md", "exec"), {})  # noqa: S102
    noisy, clean = read_points("noisy.xyz"), read_points("noisy_clean.ply")
    assert len(clean) == len(noisy) == 10000
    # The example's output is the CLI's denoised example, row for row.
    np.testing.assert_allclose(clean.xyz, read_points("denoised.ply").xyz, atol=1e-5)
