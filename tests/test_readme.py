"""Every Python example in the README runs and prints what the README says it prints."""

import contextlib
import io
import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_examples_run_and_print_what_they_claim():
    blocks = _python_blocks()
    assert blocks, "README has no python example"
    for block in blocks:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, str(README), "exec"), {})
        printed = out.getvalue().splitlines()
        claimed = [
            line.split("# ", 1)[1].strip()
            for line in block.splitlines()
            if line.lstrip().startswith("print(") and "# " in line
        ]
        assert len(printed) >= len(claimed)
        printing = [line for line in block.splitlines() if line.lstrip().startswith("print(")]
        for line, shown in zip(printing, printed, strict=False):
            if "# " in line:
                assert shown.strip() == line.split("# ", 1)[1].strip(), line
