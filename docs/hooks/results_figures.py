"""MkDocs hook: publish the committed figures of ``results/<study>/*.png`` with the site, so that
the results page shows the figures the experiments wrote (no copies kept under ``docs/``)."""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[2]


def on_files(files: Files, config) -> Files:
    results = ROOT / "results"
    for png in sorted(results.glob("*/*.png")):
        rel = png.relative_to(ROOT).as_posix()  # results/<study>/<name>.png
        files.append(
            File(rel, src_dir=str(ROOT), dest_dir=config["site_dir"], use_directory_urls=False)
        )
    return files
