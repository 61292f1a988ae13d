"""Builds and runs the C++ tests of the minimal solvers (cpp/tests/test_solvers.cpp): the quartic,
P3P, the 4-point PnP, EPnP and Kabsch, checked against known roots and ground-truth poses."""
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build" / "cpp-tests"  # kept between runs: only changed sources are rebuilt


def _configure():
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed")
    proc = subprocess.run(
        ["cmake", "-S", str(ROOT), "-B", str(BUILD), "-DCMAKE_BUILD_TYPE=Release", "-DMVPNP_BUILD_TESTS=ON",
         "-DMVPNP_BUILD_PYTHON=OFF"],
        capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        if re.search(r"Ceres|Eigen3", proc.stdout + proc.stderr) and "Could not find" in proc.stdout + proc.stderr:
            pytest.skip("Ceres or Eigen (libceres-dev, libeigen3-dev) is not installed")
        pytest.fail("cmake configure failed:\n" + proc.stdout + proc.stderr)


def test_cpp_solvers():
    _configure()
    jobs = str(min(2, os.cpu_count() or 1))
    build = subprocess.run(["cmake", "--build", str(BUILD), "--target", "test_solvers", "-j", jobs],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    run = subprocess.run([str(BUILD / "test_solvers")], capture_output=True, text=True, timeout=60)
    last = run.stdout.strip().splitlines()[-1] if run.stdout.strip() else ""
    assert run.returncode == 0, run.stdout + run.stderr
    m = re.fullmatch(r"(\d+) passed, 0 failed", last)
    assert m and int(m.group(1)) > 100, run.stdout
