"""docs/configs.md is the current output of tools/config_tables.py, and every field in it has a meaning."""

import dataclasses
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import config_tables

DOC = ROOT / "docs" / "configs.md"
RERUN = "docs/configs.md is stale: rerun `python tools/config_tables.py > docs/configs.md` and commit the result"


def test_configs_md_is_generated():
    assert DOC.read_text() == config_tables.render(), RERUN


def test_every_field_documented_once_with_a_meaning():
    text = DOC.read_text()
    for _, _, classes in config_tables.groups():
        for cls in classes:
            headings = re.findall(rf"^### `{cls.__name__}`", text, flags=re.MULTILINE)
            assert len(headings) == 1, f"{cls.__name__}: {len(headings)} sections in docs/configs.md"
            body = re.split(rf"^### `{cls.__name__}`.*$", text, flags=re.MULTILINE)[1]
            body = re.split(r"^##", body, maxsplit=1, flags=re.MULTILINE)[0]
            rows = re.findall(r"^\| `(\w+)` \|.*$", body, flags=re.MULTILINE)
            assert rows == [f.name for f in dataclasses.fields(cls)], f"{cls.__name__}: rows {rows}"
            for row in re.findall(r"^\| `\w+` \|.*$", body, flags=re.MULTILINE):
                cells = [c.strip() for c in re.split(r"(?<!\\)\|", row)[1:-1]]
                assert len(cells) == 4 and cells[3], (
                    f"{cls.__name__}: no meaning in {row!r}; add a trailing # comment to the field, then rerun "
                    "`python tools/config_tables.py > docs/configs.md`")
    assert not config_tables.missing_meanings(), config_tables.missing_meanings()
