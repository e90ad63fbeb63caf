"""Observation layouts of the four MuJoCo v4 locomotion tasks, for the static presets.

Each task's ``_get_obs`` (gymnasium ``envs/mujoco/*_v4.py``) returns ``qpos`` without the global x (Ant: x
and y) coordinate, then ``qvel`` (clipped to +-10 by Hopper and Walker2d). Ant-v4 made with
``use_contact_forces=True`` appends the 84 clipped external contact forces ``cfrc_ext`` (14 bodies x 6)
after them; by default (``use_contact_forces=False``) they are not in the observation. The per-index
meanings are tabulated in the v5 envs' docstrings (the same ``qpos``/``qvel`` order) and in
docs/failure-model.md. The sizes are checked against each env's ``model.nq`` / ``model.nv`` in the tests.

``velocity-only`` hides the positions, ``position-only`` the velocities; contact forces, which are neither,
are hidden by both.
"""

from __future__ import annotations

from dataclasses import dataclass

STATIC_PRESETS = ("velocity-only", "position-only")


@dataclass(frozen=True)
class ObsLayout:
    """``n_pos`` position features, then ``n_vel`` velocities, then (optionally) ``n_contact`` forces."""

    n_pos: int
    n_vel: int
    n_contact: int = 0
    """Features appended by an optional env setting (Ant-v4 ``use_contact_forces=True``); 0: none."""

    @property
    def dim(self) -> int:
        """The default observation size (positions and velocities)."""
        return self.n_pos + self.n_vel

    def positions(self) -> tuple[int, ...]:
        return tuple(range(self.n_pos))

    def velocities(self) -> tuple[int, ...]:
        return tuple(range(self.n_pos, self.dim))

    def extras(self, obs_dim: int) -> tuple[int, ...]:
        """Indices after qpos and qvel: none for the default size, the contact forces with them."""
        allowed = (self.dim, self.dim + self.n_contact) if self.n_contact else (self.dim,)
        if obs_dim not in allowed:
            raise ValueError(f"this layout has {' or '.join(map(str, allowed))} features, the observation "
                             f"has {obs_dim}")
        return tuple(range(self.dim, obs_dim))


LAYOUTS: dict[str, ObsLayout] = {
    # qpos: rootz, rooty, thigh, leg, foot (x excluded); qvel: rootx, rootz, rooty, thigh, leg, foot.
    "Hopper-v4": ObsLayout(n_pos=5, n_vel=6),
    # qpos: rootz, rooty, 3 right + 3 left joints (x excluded); qvel: rootx, rootz, rooty, 6 joints.
    "Walker2d-v4": ObsLayout(n_pos=8, n_vel=9),
    # qpos: rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot (x excluded); qvel: rootx, rootz, rooty, 6.
    "HalfCheetah-v4": ObsLayout(n_pos=8, n_vel=9),
    # qpos: z, quaternion (4), 8 hinge angles (x, y excluded); qvel: 3 linear, 3 angular, 8 hinge velocities.
    "Ant-v4": ObsLayout(n_pos=13, n_vel=14, n_contact=84),
}


def layout(env_id: str | None, preset: str) -> ObsLayout:
    """The layout of ``env_id``; a clear error for an env without one (``preset`` names who asks)."""
    if env_id is None:
        raise ValueError(f"failure preset {preset!r} hides features by the env's observation layout: it needs "
                         f"the env (one of {', '.join(LAYOUTS)})")
    if env_id not in LAYOUTS:
        raise ValueError(f"failure preset {preset!r} is defined for {', '.join(LAYOUTS)} (their documented "
                         f"qpos/qvel layouts), not for env {env_id!r}")
    return LAYOUTS[env_id]


def static_hidden(preset: str, env_id: str | None, obs_dim: int | None = None) -> tuple[int, ...]:
    """The feature indices ``preset`` hides on ``env_id`` (observation of ``obs_dim`` features, default
    the env's default size)."""
    if preset not in STATIC_PRESETS:
        raise ValueError(f"{preset!r} is not a static preset; static presets: {', '.join(STATIC_PRESETS)}")
    lay = layout(env_id, preset)
    try:
        extras = lay.extras(lay.dim if obs_dim is None else int(obs_dim))
    except ValueError as err:
        raise ValueError(f"failure preset {preset!r} on {env_id}: {err}; the layout is that of the env's "
                         "default observation settings") from None
    hidden = lay.positions() if preset == "velocity-only" else lay.velocities()
    return hidden + extras


__all__ = ["LAYOUTS", "STATIC_PRESETS", "ObsLayout", "layout", "static_hidden"]
