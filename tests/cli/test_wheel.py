"""A built wheel, installed without the source tree, carries the Hydra configs (`pkg://mta_plugin.conf`) and no
test-only module."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import mta_plugin, sys
from hydra import compose, initialize_config_module
assert mta_plugin.__file__.startswith(sys.argv[1]), mta_plugin.__file__
with initialize_config_module('mta_plugin.conf', version_base='1.3'):
    cfg = compose('train', overrides=['experiment=baseline'])
print(mta_plugin.__file__, cfg.mta.enabled, cfg.model._target_)
"""


@pytest.mark.slow
def test_wheel_install_finds_configs(tmp_path):
    dist = tmp_path / "dist"
    # build from the tracked files only: setuptools reuses a checkout's build/lib, so a wheel built in a working
    # tree can carry a module that git no longer has
    try:
        tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an unpacked sdist): build it as it is
        tracked, source = b"", ROOT
    else:
        source = tmp_path / "source"
    for name in filter(None, tracked.decode().split("\0")):
        if (ROOT / name).is_file() and not (ROOT / name).is_symlink():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(source)],
                   check=True, timeout=600)
    wheel = next(dist.glob("mta_plugin-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for required in ("mta_plugin/conf/train.yaml", "mta_plugin/conf/experiment/demo.yaml",
                     "mta_plugin/conf/mta/default.yaml", "mta_plugin/conf/__init__.py",
                     "mta_plugin/conf/callbacks/default.yaml", "mta_plugin/conf/paths/default.yaml",
                     "mta_plugin/conf/hydra/default.yaml", "mta_plugin/conf/scale/demo.yaml",
                     "mta_plugin/conf/scale/paper.yaml"):
        assert required in names, required
    # the reference implementations the tests and benchmarks compare against stay out of the wheel
    assert not [n for n in names if n.endswith(("metrics/reference.py", "_reference.py"))], names
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, timeout=600)
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = f"import sys; sys.path.insert(0, {str(site)!r})\n" + PROBE
    out = subprocess.run([sys.executable, "-I", "-c", code, str(site)],
                         capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "False mta_plugin.reference.lit.ReferenceLitModule" in out.stdout
