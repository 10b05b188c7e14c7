"""Every command block of the README and docs runs as written.

All `datagen ...` / `nersemble-scan ...` lines of the README and docs/*.md code blocks are extracted (comments
stripped, `&&` chains split; synopses with `[optional]` parts are usage text, not commands, and skipped).
- Every one must parse with the real CLI parser (a required option the README leaves out fails here).
- The README's command blocks then run for real, in order, in an empty folder, at tiny sizes: the sizes of
  the command are kept as written except where ``TINY`` appends smaller ones (argparse: the last value wins).
  Commands whose inputs only a user has are listed in ``NEEDS_USER_DATA`` with the reason, and not run.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = ("datagen", "nersemble-scan")

# appended to a command, by its first two words, to make it cheap
TINY = {
    "scan synth": ["--texture-size", "64", "--resolution", "32"],
    "olat synth": ["--cameras", "1", "--resolution", "64", "--spp", "1"],
    "olat relight": ["--rotations", "2"],
    "pairs scans": ["--per-scan", "1", "--resolution", "64", "--spp", "1", "--denoise", "none", "--workers", "1", "--no-progress"],
}
# commands of the README that need what only a user has (their parsing is still checked)
NEEDS_USER_DATA = {
    "scan import Head.obj": "a user's scan (tests/test_scan_import.py imports user-form heads)",
    "scan landmarks scans/Head": "the user's imported scan (tests/test_scan_landmarks.py annotates procedural heads)",
    "render scene.json": "a scene JSON of the user's (docs/rendering.md; tests/test_render_backends.py renders scenes)",
    "consistency --builtin": "256 px x 256 spp in both renderers (tests/test_consistency.py runs it at 64 spp)",
    "pairs olat": "a FaceOLAT download at /data/FaceOLAT (tests/test_pairs_olat.py runs the synthetic subject)",
    "align photo.jpg": "a photo of the user's (tests/test_align.py aligns the FFHQ fixtures)",
    "eval predictions/": "a model's predictions (tests/test_eval_cli.py)",
    "hdri index ~/hdris": "the user's own HDRI folder (tests/test_hdri_library.py indexes folders)",
    "hdri fetch polyhaven": "the network (Poly Haven's API; tests/test_polyhaven.py fetches from a local server)",
    "build --nersemble ROOT": "a NeRSemble download (tests/test_nersemble_release.py builds the synthetic fixture)",
}


def doc_commands(path: Path) -> list[list[str]]:
    """The command lines (as argv lists, program first) of the fenced code blocks of one Markdown file."""
    commands, in_block, lines = [], False, []
    for line in path.read_text(encoding="utf-8").splitlines():  # join shell continuations (a trailing backslash)
        if lines and lines[-1].endswith("\\"):
            lines[-1] = lines[-1][:-1] + " " + line.strip()
        else:
            lines.append(line)
    for line in lines:
        if line.startswith("```"):
            in_block = not in_block
            continue
        if not in_block or line[:1].isspace():  # indented lines continue a synopsis
            continue
        text = re.sub(r"\s+#.*$", "", line).strip()
        for part in text.split("&&"):
            part = part.strip()
            if part.split(" ", 1)[0] in PROGRAMS and "[" not in part and "$(" not in part:
                commands.append(shlex.split(part))
    return commands


def _parser(program: str):
    if program == "datagen":
        from datagen.cli import build_parser
    else:
        from nersemble_scan.cli import build_parser
    return build_parser()


ALL = [(p.relative_to(ROOT).as_posix(), argv) for p in DOCS for argv in doc_commands(p)]


def test_the_docs_have_commands():
    files = {f for f, _ in ALL}
    assert {"README.md", "docs/rendering.md", "docs/consumers.md", "docs/nersemble_scan.md"} <= files
    assert any(argv[1:3] == ["scan", "synth"] for _, argv in ALL)


@pytest.mark.parametrize("doc,argv", ALL, ids=[f"{f}:{' '.join(a[:3])}" for f, a in ALL])
def test_every_documented_command_parses(doc, argv):
    try:
        args = _parser(argv[0]).parse_args(argv[1:])
    except SystemExit as exc:  # argparse's error exit: a required option is missing, a choice is wrong, ...
        pytest.fail(f"{doc}: `{' '.join(argv)}` does not parse (exit {exc.code})")
    assert getattr(args, "func", None) is not None, f"{doc}: `{' '.join(argv)}` names no command"


def _skip_reason(argv: list[str]) -> str | None:
    line = " ".join(argv[1:])
    return next((why for key, why in NEEDS_USER_DATA.items() if line.startswith(key) or key in line), None)


@pytest.mark.slow
@pytest.mark.mitsuba
def test_readme_commands_run_as_written(tmp_path, monkeypatch):
    from datagen.cli import main as datagen_main

    monkeypatch.chdir(tmp_path)
    ran = []
    for argv in doc_commands(ROOT / "README.md"):
        if argv[0] != "datagen" or argv[1] in ("demo",) or _skip_reason(argv):
            continue
        extra = TINY.get(" ".join(argv[1:3]), [])
        assert datagen_main(["-q", *argv[1:], *extra]) == 0, " ".join(argv)
        ran.append(" ".join(argv[1:3]))
    assert {"hdri index", "scan synth", "olat synth", "olat relight", "pairs scans", "manifest verify", "manifest export"} <= set(ran)
    assert len(list((tmp_path / "scans").iterdir())) == 4  # `--count 4` as written
    assert (tmp_path / "pairs_s" / "opendelight").is_dir() and (tmp_path / "pairs_s" / "webdataset" / "shards.json").is_file()
