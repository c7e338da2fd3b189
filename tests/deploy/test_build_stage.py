"""The Dockerfile's build stage, without a Docker engine: its export command, run in a
folder that holds exactly what the stage COPYs, with nothing of the checkout importable.
An import the stage does not carry (as service.runtime once was) fails here, not only in a
real `docker build` (`make image-test` runs that one). The whole export in that folder is
the bundle of the runtime-venv test (tests/deploy/test_runtime_venv.py)."""

from __future__ import annotations

from pathlib import Path


def test_the_tree_is_what_the_stage_copies_and_no_more(build_tree, build_stage):
    top = {p.name for p in build_tree.iterdir()}
    assert top == {Path(c).parts[0] for c in build_stage.copied()}, top
    assert (build_tree / "models" / "default" / "model.pt").is_file()


def test_the_export_loads_with_only_what_the_stage_copies(build_tree, export_argv, isolated):
    """Seconds: the export and everything it imports when it loads (argparse's --help runs
    after those imports), so that a missing package fails the fast part of the suite."""
    proc = isolated(export_argv[:3] + ["--help"], build_tree, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "--checkpoint" in proc.stdout


def test_the_isolation_hides_what_the_tree_lacks(build_tree, isolated, tmp_path):
    """The check above can fail: a package of the checkout that is not in the tree cannot
    be imported there, though the venv's editable install would find it."""
    proc = isolated(["python", "-m", "bench", "--help"], build_tree, timeout=120)
    assert proc.returncode != 0 and "No module named bench" in proc.stderr, proc.stderr[-2000:]
