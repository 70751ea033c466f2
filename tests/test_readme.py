"""The README's example runs as written."""

import pathlib
import re

README = pathlib.Path(__file__).parent.parent / "README.md"


def test_readme_example_runs(capsys):
    text = README.read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out
    shape, worst, grad = out.split(") ")[0] + ")", *out.split(") ")[1].split()
    assert shape == "(11, 11)"
    assert 0.5 < float(worst) < 2.5  # the robust baseline is worst at Δθ=+0.5, Δb=−0.5 (≈0.96 rad over 30 s)
    assert float(grad) != 0.0


def test_readme_quickstart_has_exactly_two_commands():
    text = README.read_text()
    quick = text[text.index("## Quickstart"):text.index("## Example")]
    commands = [l for l in re.findall(r"```bash\n(.*?)```", quick, re.S)]
    lines = [l for block in commands for l in block.splitlines() if l and not l.startswith("#")]
    assert len(lines) == 2
    ci = (README.parent / ".ci" / "run").read_text()
    assert lines[1] in ci  # CI runs command (b) verbatim


def test_readme_bring_your_own_system_runs(capsys):
    text = README.read_text()
    section = text[text.index("## Bring your own system"):text.index("## Reproduce the thesis")]
    block = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})
    lines = capsys.readouterr().out.strip().splitlines()
    peaks = [float(v) for v in lines[0].strip("[]").split()]
    assert len(peaks) == 3 and all(p <= 1.0 + 1e-6 for p in peaks)  # the wall at 1 m holds for every true mass
    grads = [float(v) for v in lines[1].strip("[]").split()]
    assert len(grads) == 2 and all(abs(g) > 0 for g in grads)
