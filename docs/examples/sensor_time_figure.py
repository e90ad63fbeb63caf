"""One Hopper-v4 episode's true and reported readings under docs/examples/sensor-time.toml: a delayed, a slow
and a failing sensor (docs/failure-model.md). The hopper is driven by seed 1 of the study's MLP trained without
failures, acting on the true readings, so the trajectory is the same whatever the sensors report; the
standalone wrapper (SensorFailure) gives what the sensors report.

    python docs/examples/sensor_time_figure.py [OUT.png]
"""
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import sensorppo
from sensorppo.failure import SensorFailure

HERE = Path(__file__).resolve().parent
RUN = HERE.parent / "results" / "study-hopper-200k" / "Hopper-v4" / "mlp" / "none" / "seeds-1-4"
STEPS = 120
SHOWN = (("thigh_angle", "delayed: delay = 3"), ("torso_angvel", "slow: period = 5"),
         ("foot_angle", "failing: p_fail = 0.08, p_recover = 0.25, fault zero"))

out = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "sensor-time.png"
policy = sensorppo.load(RUN)
env = SensorFailure(gym.make("Hopper-v4"), preset=str(HERE / "sensor-time.toml"))
names = env.params.names
d = env.obs_dim
seen, _ = env.reset(seed=7)
true = [env.unwrapped._get_obs()]
reported, masks = [seen[:d]], [seen[d:]]
state, start = policy.initial_state(1), np.array([True])
for _ in range(STEPS - 1):
    action, state = policy.act(true[-1][None], None, state, start)
    start = np.array([False])
    seen, _, terminated, truncated, _ = env.step(np.clip(action[0], -1.0, 1.0))
    true.append(env.unwrapped._get_obs())
    reported.append(seen[:d])
    masks.append(seen[d:])
    if terminated or truncated:
        break
true_m, rep_m, mask_m = np.array(true), np.array(reported), np.array(masks)
t = np.arange(len(true_m))

fig = Figure(figsize=(9, 6.6), layout="constrained")
FigureCanvasAgg(fig)
axes = fig.subplots(len(SHOWN), 1, sharex=True)
for ax, (name, label) in zip(axes, SHOWN, strict=True):
    i = names.index(name)
    down = mask_m[:, i] == 0
    for s in np.flatnonzero(down):
        ax.axvspan(s - 0.5, s + 0.5, color="tab:red", alpha=0.18, lw=0)
    ax.plot(t, true_m[:, i], color="0.25", lw=1.2, label="true reading")
    ax.step(t, rep_m[:, i], where="mid", color="tab:blue", lw=1.4, label="reported")
    ax.set_title(f"{name} ({label})", loc="left", fontsize=10)
    ax.set_ylabel("raw value")
    ax.grid(alpha=0.3)
axes[0].legend(loc="upper right", fontsize=8)
axes[-1].plot([], [], color="tab:red", alpha=0.4, lw=6, label="failed (mask 0)")
axes[-1].legend(loc="upper right", fontsize=8)
axes[-1].set_xlabel("step of the episode")
fig.suptitle(f"Hopper-v4, the first {len(t)} steps of one episode (env seed 7): true vs reported readings under "
             "docs/examples/sensor-time.toml",
             fontsize=10)
fig.savefig(out, dpi=110)
print(f"figure: {out} ({len(t)} steps)")
