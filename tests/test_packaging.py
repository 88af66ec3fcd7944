"""What pip users get: the source distribution holds everything a build and the tests need, the
installed metadata pins the torch the library was built against, and importing the source folder
instead of the installed package says so."""

import importlib.machinery
import pathlib
import shutil
import subprocess
import sys
import tarfile

import pytest
import torch

import dcvsm_ext

ROOT = pathlib.Path(__file__).resolve().parents[1]
needs_source = pytest.mark.skipif(not (ROOT / "setup.py").is_file(), reason="needs the source tree")


@needs_source
def test_the_sdist_holds_what_a_build_and_the_tests_need(tmp_path):
    """(tests/test_pretrained.py imports a script of benchmarks/.) Built from a copy: setuptools
    makes its release tree in the current folder."""
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "scratch", "runs", "*.so", "__pycache__", "*.egg-info", "dcvsm_demo.png"))
    subprocess.run([sys.executable, "setup.py", "-q", "egg_info", "--egg-base", str(tmp_path), "sdist",
                    "--dist-dir", str(tmp_path)], cwd=source, check=True, capture_output=True)
    (archive,) = tmp_path.glob("*.tar.gz")
    with tarfile.open(archive) as tar:
        names = {pathlib.Path(*pathlib.Path(n).parts[1:]).as_posix() for n in tar.getnames()}
    folders = ("csrc", "dcvsm_ext", "python/dcvsmnet", "tests", "benchmarks")
    expected = {p.relative_to(source).as_posix() for folder in folders for p in (source / folder).rglob("*")
                if p.is_file()}
    assert any(n.endswith(".cu") for n in expected) and any(n.endswith(".h") for n in expected)
    assert "python/dcvsmnet/weights/dcvsmnet_procedural.pt" in expected
    expected |= {"setup.py", "pyproject.toml", "CMakeLists.txt", "README.md", "MANIFEST.in"}
    assert sorted(expected - names) == []
    requires = (next(tmp_path.glob("*.egg-info")) / "requires.txt").read_text().split()
    assert f"torch=={torch.__version__.split('+')[0]}" in requires  # the binary works with this torch only


def _import_error(folder: pathlib.Path) -> str:
    # The current folder first, as for `python -c` (an editable install's finder would answer first).
    code = ("import sys; sys.meta_path = [f for f in sys.meta_path if 'editable' not in repr(f)]; "
            "sys.path.insert(0, ''); import dcvsm_ext")
    result = subprocess.run([sys.executable, "-c", code], cwd=folder, capture_output=True, text=True)
    assert result.returncode == 1
    return result.stderr.strip().splitlines()[-1]


def test_an_import_without_the_compiled_library_says_why(tmp_path):
    package = tmp_path / "dcvsm_ext"
    package.mkdir()
    for source in pathlib.Path(dcvsm_ext.__file__).parent.glob("*.py"):
        (package / source.name).write_bytes(source.read_bytes())
    assert _import_error(tmp_path).endswith(
        "it is missing: reinstall with `pip install --no-build-isolation .` from the source folder")
    (tmp_path / "setup.py").write_text("")  # the clone's root: its source folder was found first
    assert _import_error(tmp_path).endswith(
        f"{package} is a source folder without it, which Python imports before an installed copy when it is "
        "the current folder: run from another folder, or build it in place with `python setup.py build_ext --inplace`")
    (package / f"_C{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"not a library")
    assert _import_error(tmp_path).endswith(f"{package}'s copy does not load with this torch: rebuild it with "
                                            "`python setup.py build_ext --inplace`")
