"""What pip users get: the source distribution holds everything a build and the tests need, the
installed metadata pins the torch the library was built against, and importing the source folder
instead of the installed package says so."""

import importlib.machinery
import pathlib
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
    subprocess.run([sys.executable, "setup.py", "-q", "egg_info", "--egg-base", str(tmp_path), "sdist",
                    "--dist-dir", str(tmp_path)], cwd=ROOT, check=True, capture_output=True)
    (archive,) = tmp_path.glob("*.tar.gz")
    with tarfile.open(archive) as tar:
        names = {pathlib.Path(*pathlib.Path(n).parts[1:]).as_posix() for n in tar.getnames()}
    wanted = [p for folder in ("csrc", "dcvsm_ext", "python/dcvsmnet", "tests") for p in (ROOT / folder).rglob("*")
              if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".so", ".pyc")]
    wanted = {p.relative_to(ROOT).as_posix() for p in wanted}
    assert any(n.endswith(".cu") for n in wanted) and any(n.endswith(".h") for n in wanted)
    assert any(n.startswith("python/dcvsmnet/weights/") for n in wanted)
    missing = wanted | {"setup.py", "pyproject.toml", "CMakeLists.txt", "README.md", "MANIFEST.in"}
    assert sorted(missing - names) == []
    assert not [n for n in names if n.endswith(".so") or n.startswith(("scratch/", "build/", "runs/"))]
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
    assert f"Python found the source folder {package} before the installed package: run from another " \
           "folder, or build the library in place with `python setup.py build_ext --inplace`" in _import_error(tmp_path)
    (package / f"_C{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"not a library")
    assert _import_error(tmp_path).endswith(f"{package}'s copy does not load with this torch: rebuild it with "
                                            "`python setup.py build_ext --inplace`")
