"""Episode traces: one evaluation episode with its masks, observations, actions and rewards; its video.

``sensorppo evaluate RUN --trace`` records, under each condition, the first evaluation episode of the
first evaluated seed (:class:`TraceRecorder`, fed by :func:`sensorppo.analysis.evaluate.run_episodes`) and
writes it to ``RUN_DIR/traces/<condition>.npz`` (:func:`save_trace`). Per step t of the episode:

- ``mask [T, d]``: the true 0/1 sensor mask of observation t (also under ``+unannounced``, where the
  policy is shown ones instead);
- ``raw [T, d]``: the env's observation; ``features [T, d]``: it normalized with the frozen training
  statistics and clipped (what the fault modes act on); ``seen [T, D_in]``: what the policy received;
- ``actions [T, A]``: the policy-mean action (before the pipeline clips it to the action bounds); for a
  Discrete action space ``actions [T]``, the argmax integers;
- ``rewards [T]``: the env's raw reward for that action.

``--video`` replays the recorded actions in an env that renders (the same env seed, so the same
trajectory; :func:`write_video`) and writes a GIF, or an MP4 where imageio has an FFmpeg backend, with the
failed sensors listed on every frame. Where the env cannot render (MuJoCo without ``MUJOCO_GL=egl`` or
``osmesa`` and no display; CartPole without pygame) it is skipped with the reason (:func:`render_unavailable`).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sensorppo.envs.custom import EnvSpec, make_gym_env, resolve_env
from sensorppo.rundir import TRACES
from sensorppo.util import atomic_write, make_dir

TRACE_DIR = TRACES
TRACE_ARRAYS = ("mask", "raw", "features", "seen", "actions", "rewards", "groups")
OFFSCREEN_BACKENDS = ("egl", "osmesa")


@dataclass
class TraceRecorder:
    """Collects the first episode of env ``index`` while :func:`run_episodes` plays.

    ``begin`` takes the pipeline right after its reset, ``step`` after every step; recording stops when
    that env's first episode ends (``done``).
    """

    index: int = 0
    rows: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in TRACE_ARRAYS[:-1]})
    episode_return: float = math.nan
    done: bool = False

    def begin(self, pipe: Any, seen: np.ndarray) -> None:
        """The episode's first observation (``seen``: the pipeline's output after reset, [K, D_in])."""
        self._observe(pipe, seen)

    def step(self, pipe: Any, action: np.ndarray, result: Any) -> None:
        """One pipeline step: the action taken [K, A], the step's result (``StepResult``)."""
        if self.done:
            return
        i = self.index
        # Continuous actions as float32 [A]; a Discrete action space's integer actions as they are.
        a = np.asarray(action[i])
        self.rows["actions"].append(a.copy() if np.issubdtype(a.dtype, np.integer) else a.astype(np.float32))
        self.rows["rewards"].append(np.float64(pipe.last_reward[i]))
        ended = [ret for k, ret, _ in result.episodes if k == i]
        if ended:
            self.episode_return, self.done = float(ended[0]), True
        else:
            self._observe(pipe, result.obs)

    def _observe(self, pipe: Any, seen: np.ndarray) -> None:
        i = self.index
        raw = pipe.last_raw[i].copy()
        mean, var = pipe.obs_rms.mean[i], pipe.obs_rms.var[i]
        # The pipeline's normalization (float32, clipped), recomputed for the record.
        norm = np.clip(((raw - mean) / np.sqrt(var + 1e-8)).astype(np.float32), -pipe.obs_clip, pipe.obs_clip)
        self.rows["raw"].append(raw)
        self.rows["features"].append(norm)
        self.rows["mask"].append(pipe.last_mask[i].astype(np.float32))
        self.rows["seen"].append(np.asarray(seen[i], dtype=np.float32).copy())

    def arrays(self, groups: np.ndarray) -> dict[str, np.ndarray]:
        """The recorded episode as arrays (``T`` = its length), with the feature groups."""
        if not self.done:
            raise ValueError("the traced episode has not ended yet; nothing to save")
        out = {k: np.stack(v) for k, v in self.rows.items()}
        out["groups"] = np.asarray(groups, dtype=np.int64)
        return out


def trace_path(run_dir: str | Path, condition: str, suffix: str = ".npz") -> Path:
    """``RUN_DIR/traces/<condition><suffix>``; the '/' of a condition file's path become '_' (one name, inside
    traces/)."""
    name = str(condition).replace("/", "_").replace("\\", "_")
    return Path(run_dir) / TRACE_DIR / f"{name}{suffix}"


def save_trace(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write one trace (arrays plus scalar metadata: condition, env, encoder, seed, ...) as ``.npz``."""
    path = Path(path)
    make_dir(path.parent)
    scalars = {k: np.asarray(v) for k, v in meta.items()}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: savez adds no suffix
            np.savez_compressed(f, **arrays, **scalars)

    atomic_write(path, write)  # a reader never sees half a file; never through a link
    return path


def load_trace(path: str | Path) -> dict[str, Any]:
    """A saved trace: arrays as arrays, metadata as Python scalars and strings."""
    with np.load(path, allow_pickle=False) as data:
        return {k: (data[k] if data[k].ndim else data[k].item()) for k in data.files}


# ---------------------------------------------------------------------------------------------- video


@functools.lru_cache(maxsize=8)
def render_unavailable(env_id: str | EnvSpec = "Hopper-v4") -> str | None:
    """Why ``env_id`` (an id or a run's :class:`EnvSpec`) cannot render offscreen here, or None when it can
    (one frame is tried). MuJoCo envs need an offscreen backend or a display; other envs (CartPole's pygame
    renderer, a user's own) are simply tried."""
    mujoco = is_mujoco_env(env_id)
    backend = os.environ.get("MUJOCO_GL", "")
    if mujoco and backend not in OFFSCREEN_BACKENDS and not os.environ.get("DISPLAY"):
        return (f"MuJoCo cannot render offscreen here (MUJOCO_GL={backend or 'unset'}, no DISPLAY); set "
                "MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (software) before starting")
    name = EnvSpec.of(env_id).id
    try:
        env = _render_env(env_id)
        try:
            env.reset(seed=0)
            frame = env.render()
        finally:
            env.close()
    except Exception as exc:  # any backend failure means no video, never a failed evaluation
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        where = f"MuJoCo could not render {name} with MUJOCO_GL={backend or 'unset'}" if mujoco \
            else f"{name} could not render an rgb_array frame"
        return f"{where}: {type(exc).__name__}: {first}"
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        return f"rendering {name} returned {type(frame).__name__}, not an RGB frame"
    return None


def is_mujoco_env(env_id: str | EnvSpec) -> bool:
    """Whether ``env_id``'s registered entry point is one of gymnasium's MuJoCo envs (or otherwise names
    mujoco), after the env's own imports."""
    spec = gym.spec(resolve_env(env_id))
    entry = spec.entry_point if isinstance(spec.entry_point, str) else getattr(spec.entry_point, "__module__", "")
    return "mujoco" in (entry or "").lower()


def _render_env(env_id: str | EnvSpec, size: int = 320) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the v4 deprecation chatter
        # A run's own env comes with its imports and kwargs; only MuJoCo envs take a frame size.
        extra = {"width": size, "height": size} if is_mujoco_env(env_id) else {}
        return make_gym_env(env_id, render_mode="rgb_array", **extra)


def video_suffix() -> str:
    """``.mp4`` where imageio has an FFmpeg backend (imageio-ffmpeg or PyAV), ``.gif`` otherwise."""
    has_mp4 = any(importlib.util.find_spec(m) is not None for m in ("imageio_ffmpeg", "av"))
    return ".mp4" if has_mp4 else ".gif"


def failed_caption(mask: np.ndarray, step: int, condition: str) -> str:
    """``"paper  t=12  failed: 0 3 7 (3/11)"``: the sensors down in one observation."""
    down = np.flatnonzero(np.asarray(mask) < 0.5)
    listed = " ".join(map(str, down)) if down.size else "none"
    return f"{condition}  t={step}  failed: {listed} ({down.size}/{np.asarray(mask).size})"


def write_video(trace: dict[str, Any], path: str | Path, eval_env_seed: int, fps: int = 50,
                size: int = 320, spec: EnvSpec | None = None) -> Path:
    """Replay ``trace``'s actions in a rendering env reset with ``eval_env_seed`` and write the frames
    (each with :func:`failed_caption`) to ``path`` (GIF or MP4 by its suffix). ``spec``: the run's env with
    its imports and kwargs (default: the trace's env id). Raises ``RuntimeError``
    when the replay leaves the recorded trajectory (the video would show another episode)."""
    import gymnasium as gym
    import imageio.v3 as iio

    env = _render_env(spec or str(trace["env"]), size)
    frames = []
    try:
        obs, _ = env.reset(seed=int(eval_env_seed))
        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        low, high = (None, None) if discrete else (env.action_space.low, env.action_space.high)
        for t, action in enumerate(trace["actions"]):
            if not np.allclose(obs, trace["raw"][t], rtol=0.0, atol=1e-6):
                raise RuntimeError(f"the replay of {trace['condition']!r} left the recorded trajectory at step {t}")
            frames.append(_annotate(env.render(), failed_caption(trace["mask"][t], t, str(trace["condition"]))))
            obs, *_ = env.step(int(action) if discrete else np.clip(action, low, high))
    finally:
        env.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


def _annotate(frame: np.ndarray, caption: str) -> np.ndarray:
    """``frame`` with ``caption`` in white on a dark band across its top (readable on any scene)."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=max(10, image.width // 28))
    band = draw.textbbox((0, 0), caption, font=font)[3] + 8
    draw.rectangle((0, 0, image.width, band), fill=(20, 20, 20))
    draw.text((4, 4), caption, fill=(255, 255, 255), font=font)
    return np.asarray(image)


__all__ = ["TRACE_DIR", "TraceRecorder", "failed_caption", "load_trace", "render_unavailable", "save_trace",
           "trace_path", "video_suffix", "write_video"]
