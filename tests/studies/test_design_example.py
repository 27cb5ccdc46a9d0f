"""docs/DESIGN.md §5.1's example of adding a study is real code: run it as written."""

import re
from pathlib import Path

import pytest

from studies.runtime.contract import StudyResult

DESIGN = Path(__file__).resolve().parents[2] / "docs" / "DESIGN.md"


def _example() -> str:
    text = DESIGN.read_text()
    section = text[text.index("### 5.1 The study contract"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_design_example_is_a_study_on_the_contract(tmp_path):
    code = _example()
    assert len(code.strip().splitlines()) <= 25
    ns: dict = {}
    exec(compile(code, str(DESIGN), "exec"), ns)
    lines: list[str] = []
    result = ns["run"](ns["SquaresConfig"].quick(), tmp_path / "sq", progress=lines.append)
    assert isinstance(result, StudyResult)
    assert result.headline == {"largest": 4} and lines == ["3 rows"]
    assert (tmp_path / "sq" / "squares.csv").read_text().splitlines() == ["k,square", "0,0", "1,1", "2,4"]
    again = ns["run"](ns["SquaresConfig"].quick(), tmp_path / "sq")  # the same settings: it resumes
    assert again.tables == result.tables
    with pytest.raises(Exception, match="squares|settings|refus"):
        ns["run"](ns["SquaresConfig"](n=4), tmp_path / "sq")  # another grid into the folder is refused
    with pytest.raises(ValueError, match="n must be in"):
        ns["SquaresConfig"](n=0)
