"""The wheel holds the environment and no policy: the package's Python
files and one abi3 extension module that links no libtorch."""

import subprocess
import zipfile

import pytest
from conftest import ROOT


def test_the_wheel_is_abi3_with_no_libtorch(tmp_path):
    wheels = sorted((ROOT / "target" / "wheels").glob("dialnav-*.whl"))
    if len(wheels) != 1:
        pytest.fail(f"expected one wheel in target/wheels (scripts/python-wheel builds it), found {wheels}")
    wheel = wheels[0]
    assert "-cp310-abi3-" in wheel.name, wheel.name
    names = zipfile.ZipFile(wheel).namelist()
    package = sorted(n for n in names if not n.startswith("dialnav-0.1.0.dist-info/"))
    modules = [n for n in package if n.endswith(".so")]
    assert modules == ["dialnav/_native.abi3.so"], package
    assert {"dialnav/__init__.py", "dialnav/env.py", "dialnav/vector.py", "dialnav/sb3.py"} <= set(package)
    assert not any("torch" in n for n in names), names
    so = tmp_path / "_native.abi3.so"
    so.write_bytes(zipfile.ZipFile(wheel).read(modules[0]))
    dynamic = subprocess.run(["readelf", "-d", str(so)], check=True, capture_output=True, text=True).stdout
    needed = [line.split("[")[1].rstrip("]") for line in dynamic.splitlines() if "(NEEDED)" in line]
    assert needed, dynamic
    assert all(n.startswith(("libc.so", "libm.so", "libgcc_s.so", "ld-linux", "libpthread", "libdl")) for n in needed), needed
