"""Adding an encoder is adding its file: modules of sensorppo.encoders are discovered and registered."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import sensorppo

TOY = '''
from sensorppo.encoders.mlp import MLPEncoder
from sensorppo.encoders.base import register_encoder

register_encoder("toy")(MLPEncoder)
'''


def test_a_new_module_in_the_package_is_a_new_encoder(tmp_path):
    package = Path(sensorppo.__file__).parent
    copy = tmp_path / "sensorppo"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "encoders" / "toy.py").write_text(TOY)
    code = ("from sensorppo.encoders import known_encoders; from sensorppo.analysis.names import encoder_label;"
            "print(known_encoders()); print(encoder_label('toy'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={"PYTHONPATH": str(tmp_path)},
                         capture_output=True, text=True, check=True).stdout
    assert "'toy'" in out.splitlines()[0] and {"mlp", "gru", "transformer"} <= set(eval(out.splitlines()[0]))
