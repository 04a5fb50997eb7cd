"""MkDocs hook: serve the committed figures under results/ in the site, without copying them into docs/.

MkDocs only builds files under docs/, and a strict build fails on a link to anything else. The figures stay
where the benchmark scripts write them (results/**/*.png); this hook adds each to the site at the same path
(site/results/...), under the name a page in docs/ links it by (../results/...), so the same link works on
the built site and when the Markdown is read in the repository, and a missing figure fails the strict build.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, InclusionLevel

ROOT = Path(__file__).resolve().parents[2]
PATTERNS = ("results/**/*.png",)


def on_files(files, config):
    for pattern in PATTERNS:
        for path in sorted(ROOT.glob(pattern)):
            rel = path.relative_to(ROOT).as_posix()
            # included explicitly: MkDocs' default exclusion of names starting with "." would take "../"
            f = File(rel, src_dir=str(ROOT), dest_dir=config["site_dir"],
                     use_directory_urls=config["use_directory_urls"], inclusion=InclusionLevel.INCLUDED)
            f.src_uri = "../" + rel          # the name docs/*.md link it by
            f.dest_uri = rel                 # where it lands in the site
            f.abs_src_path = str(path)       # where it is read from (else derived from src_uri)
            files.append(f)
    return files
