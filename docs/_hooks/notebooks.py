"""MkDocs hook: publish `notebooks/*.ipynb` as pages of the site.

The notebooks stay where the test suite executes them, in `notebooks/` at the
repository root (outside `docs_dir`). This hook adds each one to the site's files as
`notebooks/<name>.ipynb`, before mkdocs-jupyter renders them with their stored
outputs (a higher priority runs first), and lists in the nav's "Examples" section
every notebook that mkdocs.yml does not name yet, titled by its first heading.
"""

import json
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File


ROOT = Path(__file__).resolve().parents[2]
SECTION = "Examples"


def _notebooks() -> list[Path]:
    return sorted((ROOT / "notebooks").glob("*.ipynb"))


def _title(notebook: Path) -> str:
    for cell in json.loads(notebook.read_text(encoding="utf-8"))["cells"]:
        if cell["cell_type"] == "markdown":
            for line in "".join(cell["source"]).splitlines():
                if line.startswith("# "):
                    return line[2:].strip()
    return notebook.stem


def _paths(entries) -> set[str]:
    found = set()
    for entry in entries:
        value = next(iter(entry.values())) if isinstance(entry, dict) else entry
        if isinstance(value, str):
            found.add(value)
        elif isinstance(value, list):
            found |= _paths(value)
    return found


def on_config(config):
    for item in config["nav"] or []:
        if isinstance(item, dict) and isinstance(item.get(SECTION), list):
            listed = _paths(item[SECTION])
            for notebook in _notebooks():
                path = f"notebooks/{notebook.name}"
                if path not in listed:
                    item[SECTION].append({_title(notebook): path})
    return config


@event_priority(100)
def on_files(files, config):
    for notebook in _notebooks():
        path = notebook.relative_to(ROOT).as_posix()
        files.append(
            File(path, str(ROOT), config["site_dir"], config["use_directory_urls"])
        )
    return files
