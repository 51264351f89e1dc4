"""
The virtual environment that holds d3rlpy for the benchmarks that compare against it (``speed.py``,
``d3rlpy_finetune_terms.py``): ``benchmarks/.venv-d3rlpy`` (git-ignored), made once with the same torch as the
project's and d3rlpy 2.8.1. d3rlpy pins gymnasium 1.0, so it never enters sb3_road's own environment.
"""

import subprocess
import sys
from pathlib import Path

import torch as th

HERE = Path(__file__).resolve().parent
VENV = HERE / ".venv-d3rlpy"
D3RLPY_VERSION = "2.8.1"


def venv_python() -> Path:
    return VENV / "bin" / "python"


def ensure_d3rlpy_venv() -> Path:
    """Create ``benchmarks/.venv-d3rlpy`` once: torch first (this project's version, so that d3rlpy keeps it), then d3rlpy."""
    marker = VENV / f".d3rlpy-{D3RLPY_VERSION}-ready"
    if marker.exists():
        return venv_python()
    print(f"creating {VENV} (once) ...", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    pip = [str(venv_python()), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, f"torch=={th.__version__.split('+')[0]}"], check=True)
    subprocess.run([*pip, f"d3rlpy=={D3RLPY_VERSION}"], check=True)
    marker.touch()
    return venv_python()
