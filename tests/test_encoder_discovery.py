"""Adding an encoder is adding its file: modules of sensorppo.encoders are discovered and registered, and the
encoder's own config class becomes flags and ``arch`` fields without touching any other module."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import sensorppo
from sensorppo.encoders import EncoderConfig, build_encoder, encoder_config_class, known_encoders
from sensorppo.encoders import base as encoder_base
from sensorppo.encoders.base import CommonConfig
from sensorppo.nn.ensemble import SeedInit

TOY = '''
from dataclasses import dataclass

from sensorppo.encoders.base import CommonConfig, register_encoder
from sensorppo.encoders.mlp import MLPEncoder


@dataclass(frozen=True)
class ToyConfig(CommonConfig):
    toy_knob: int = 7
    """How toy the toy encoder is."""


class ToyEncoder(MLPEncoder):
    def __init__(self, seed_init, in_dim, cfg):
        super().__init__(seed_init, in_dim, _as_mlp(cfg))
        self.seen = cfg


def _as_mlp(cfg):
    from sensorppo.encoders.mlp import MLPConfig
    return MLPConfig(hidden_size=cfg.hidden_size, num_layers=cfg.num_layers)


register_encoder("toy", config=ToyConfig)(ToyEncoder)
'''

PROBE = '''
import dataclasses, subprocess, sys
from sensorppo.encoders import EncoderConfig, build_encoder, known_encoders
from sensorppo.analysis.names import encoder_label
from sensorppo.nn.ensemble import SeedInit
from sensorppo.config import TrainConfig
print(known_encoders())
print(encoder_label("toy"))
print(sorted(f.name for f in dataclasses.fields(EncoderConfig)))
enc = build_encoder("toy", SeedInit([1]), 3, EncoderConfig(toy_knob=3))
print(type(enc.seen).__name__, enc.seen.toy_knob)
print(TrainConfig.from_dict({"encoder": "toy", "arch": {"toy_knob": 5}}).arch.toy_knob)
'''


def test_a_new_module_in_the_package_is_a_new_encoder_with_its_own_knobs(tmp_path):
    package = Path(sensorppo.__file__).parent
    copy = tmp_path / "sensorppo"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "encoders" / "toy.py").write_text(TOY)
    env = {"PYTHONPATH": str(tmp_path)}
    lines = subprocess.run([sys.executable, "-c", PROBE], cwd=tmp_path, env=env, capture_output=True, text=True,
                           check=True).stdout.splitlines()
    assert "'toy'" in lines[0] and {"mlp", "gru", "transformer"} <= set(eval(lines[0]))
    assert "toy_knob" in eval(lines[2]) and "memory_len" in eval(lines[2])
    assert lines[3] == "ToyConfig 3"  # the encoder gets its own config, not the composed one
    assert lines[4] == "5"
    helptext = subprocess.run([sys.executable, "-m", "sensorppo.cli", "train", "--help"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, check=True).stdout
    assert "--toy-knob" in helptext and "How toy the toy encoder is." in " ".join(helptext.split())


def test_composed_config_is_the_union_of_the_registered_configs():
    names = {f.name for f in dataclasses.fields(EncoderConfig)}
    union = {f.name for e in known_encoders() for f in dataclasses.fields(encoder_config_class(e))}
    assert names == union


@pytest.mark.parametrize("name", known_encoders())
def test_each_encoder_is_built_from_its_own_config_only(name, monkeypatch):
    cls = encoder_config_class(name)
    got: list[object] = []
    entry = encoder_base._REGISTRY[name]
    spy = dataclasses.replace(entry, factory=lambda s, d, cfg: got.append(cfg) or entry.factory(s, d, cfg))
    monkeypatch.setitem(encoder_base._REGISTRY, name, spy)
    build_encoder(name, SeedInit([1]), 4, EncoderConfig(hidden_size=16, dropout=0.0, prompt_tokens=2, window=4))
    assert type(got[0]) is cls
    assert got[0].hidden_size == 16


def test_a_field_declared_twice_differently_is_refused(monkeypatch):
    @dataclass(frozen=True)
    class A(CommonConfig):
        knob: int = 1

    @dataclass(frozen=True)
    class B(CommonConfig):
        knob: int = 2

    registry = dict(encoder_base._REGISTRY)
    monkeypatch.setattr(encoder_base, "_REGISTRY", registry)
    encoder_base.register_encoder("a-enc", config=A)(object)
    encoder_base.register_encoder("b-enc", config=B)(object)
    with pytest.raises(TypeError, match="both declare 'knob' differently"):
        encoder_base.compose_encoder_config()


def test_register_refuses_a_config_that_is_not_a_common_config():
    with pytest.raises(TypeError, match="subclass of CommonConfig"):
        encoder_base.register_encoder("bad", config=dict)  # type: ignore[arg-type]
