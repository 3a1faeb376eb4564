"""MkDocs hook (mkdocs.yml ``hooks:``): the reference pages generated from the code's data,
the committed reports and problem-file notes mirrored into the site, and the numbers of
the hand-written pages filled from committed data.  Everything it does is in
:mod:`edopt.cli.docs`, which the tests call directly."""
from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

from edopt.cli.docs import ROOT, fill, pages

# repository folders whose files the site carries under the same paths (docs pages link
# them as ../reports/... and ../problems/...)
MIRRORED = ("reports", "problems")
SKIP = {".toml", ".py", ".jsonl", ".csv", ".npz"}


def on_files(files, config):
    for path, text in pages().items():
        if files.get_file_from_path(path) is not None:
            files.remove(files.get_file_from_path(path))
        files.append(File.generated(config, path, content=text))
    for folder in MIRRORED:
        for f in sorted((ROOT / folder).rglob("*")):
            if f.is_file() and f.suffix not in SKIP:
                rel = f.relative_to(ROOT).as_posix()
                files.append(File(rel, src_dir=str(ROOT), dest_dir=config["site_dir"],
                                  use_directory_urls=config["use_directory_urls"]))
    return files


def on_page_markdown(markdown, page, config, files):
    return fill(markdown, where=page.file.src_uri)
