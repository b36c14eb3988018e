"""MkDocs hook: publish `notebooks/*.ipynb` as pages of the site.

The notebooks stay where the test suite executes them, in `notebooks/` at the
repository root (outside `docs_dir`). This hook adds each one to the site's files as
`notebooks/<name>.ipynb`, before mkdocs-jupyter renders them with their stored
outputs (a higher priority runs first), and lists in the nav's "Examples" section
every notebook that mkdocs.yml does not name yet, titled by its first heading.

A notebook links a documentation page by its path in the repository,
`[...](../docs/page.md)`, which works on GitHub and in Jupyter; on the site the hook
points that link at the page (and warns, failing a strict build, if there is none).
"""

import json
import logging
from pathlib import Path
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File


ROOT = Path(__file__).resolve().parents[2]
SECTION = "Examples"
_DOCS_LINK = re.compile(r'href="\.\./docs/([^"#]+\.md)(#[^"]*)?"')
log = logging.getLogger("mkdocs.hooks.notebooks")
_files = None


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
    global _files
    for notebook in _notebooks():
        path = notebook.relative_to(ROOT).as_posix()
        files.append(
            File(path, str(ROOT), config["site_dir"], config["use_directory_urls"])
        )
    _files = files
    return files


def on_post_page(output, page, config):
    if not page.file.src_uri.endswith(".ipynb"):
        return output

    def site_link(match):
        target = _files.get_file_from_path(match[1])
        if target is None:
            log.warning(f"{page.file.src_uri} links ../docs/{match[1]}, which is no page")
            return match[0]
        return f'href="{target.url_relative_to(page.file)}{match[2] or ""}"'

    return _DOCS_LINK.sub(site_link, output)
