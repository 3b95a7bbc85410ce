"""Future ego trajectories as discrete tokens (the paper's policy predicts trajectory tokens decoded to 10 Hz
positions).

Tokens. The future (future_steps waypoints at dt, ego frame at t0: x forward, y left) is cut into segments of
`steps_per_token` waypoints. A token is one (acceleration, curvature) pair held over its segment; decoding
integrates a unicycle from the ego's state at t0 (position 0, heading 0, speed v0) waypoint by waypoint:

    v' = max(v + a dt, 0),  ds = (v + v') / 2 dt,  heading' = heading + kappa ds,
    p' = p + ds (cos, sin)(heading + kappa ds / 2)

so a token sequence is a trajectory at 10 Hz. Encoding is greedy and closed loop: each segment takes the token
whose decoded waypoints come closest (sum of squared distances) to the ground truth from the state the
previous tokens reached, so quantisation errors do not add up. token = accel_index * len(curvatures) + curvature_index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEFAULT_ACCELS = tuple(float(a) for a in np.linspace(-8.0, 4.0, 13))  # m/s^2, 1 m/s^2 apart
DEFAULT_CURVATURES = (-0.05, -0.035, -0.025, -0.018, -0.012, -0.007, -0.003, -0.001, 0.0,
                      0.001, 0.003, 0.007, 0.012, 0.018, 0.025, 0.035, 0.05)  # 1/m, finer near straight


@dataclass(frozen=True)
class TrajectoryTokenizer:
    future_steps: int = 50
    steps_per_token: int = 5
    dt_s: float = 0.1
    accels: tuple[float, ...] = DEFAULT_ACCELS
    curvatures: tuple[float, ...] = DEFAULT_CURVATURES
    _table: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        if self.future_steps % self.steps_per_token:
            raise ValueError(f"future_steps {self.future_steps} is not a multiple of steps_per_token {self.steps_per_token}")

    @property
    def n_tokens(self) -> int:
        """Tokens per trajectory."""
        return self.future_steps // self.steps_per_token

    @property
    def vocab(self) -> int:
        return len(self.accels) * len(self.curvatures)

    def token_values(self) -> tuple[np.ndarray, np.ndarray]:
        """(accel (V,), curvature (V,)) of every token id."""
        a = np.repeat(np.asarray(self.accels, dtype=np.float64), len(self.curvatures))
        k = np.tile(np.asarray(self.curvatures, dtype=np.float64), len(self.accels))
        return a, k

    def rollout(self, state: np.ndarray, accel: np.ndarray, kappa: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """state (..., 4) = x, y, heading, speed; accel, kappa (...,) held for `steps` waypoints.

        Returns (xy (..., steps, 2), final state (..., 4))."""
        x, y, h, v = (state[..., i].copy() for i in range(4))
        out = np.empty(state.shape[:-1] + (steps, 2))
        dt = self.dt_s
        for j in range(steps):
            v2 = np.maximum(v + accel * dt, 0.0)
            ds = 0.5 * (v + v2) * dt
            mid = h + kappa * ds / 2
            x = x + ds * np.cos(mid)
            y = y + ds * np.sin(mid)
            h = h + kappa * ds
            v = v2
            out[..., j, 0], out[..., j, 1] = x, y
        return out, np.stack([x, y, h, v], -1)

    def decode(self, tokens, v0) -> np.ndarray:
        """tokens (..., n_tokens) ints, v0 (...,) m/s -> future xy (..., future_steps, 2)."""
        tokens = np.asarray(tokens, dtype=np.int64)
        v0 = np.broadcast_to(np.asarray(v0, dtype=np.float64), tokens.shape[:-1])
        a_all, k_all = self.token_values()
        state = np.stack([np.zeros_like(v0), np.zeros_like(v0), np.zeros_like(v0), v0], -1)
        parts = []
        for i in range(tokens.shape[-1]):
            xy, state = self.rollout(state, a_all[tokens[..., i]], k_all[tokens[..., i]], self.steps_per_token)
            parts.append(xy)
        return np.concatenate(parts, axis=-2)

    def encode(self, future_xy: np.ndarray, v0: float, lookahead: bool = True) -> np.ndarray:
        """future_xy (future_steps, 2) ground truth, v0 m/s -> tokens (n_tokens,) int64 (closed loop).

        Segment by segment from the state the tokens so far reach, the token minimising the squared distance
        of its waypoints to the truth plus that of the best next token's (a one-segment look-ahead: without it
        a greedy choice matches positions with the wrong speed or heading and the next token overcorrects, so
        braking onsets and lane changes come out as alternating tokens that no policy can predict)."""
        future_xy = np.asarray(future_xy, dtype=np.float64)
        if future_xy.shape != (self.future_steps, 2):
            raise ValueError(f"future_xy must be ({self.future_steps}, 2), got {future_xy.shape}")
        a_all, k_all = self.token_values()
        V, n = self.vocab, self.steps_per_token
        # Ties (a stopped ego: every a <= 0 and every curvature give the same waypoints) go to the token
        # nearest "hold speed, straight"; 1e-9 m^2 per bin never outweighs a real difference.
        neutral = 1e-9 * (np.abs(a_all) / np.ptp(self.accels) * len(self.accels)
                          + np.abs(np.searchsorted(np.sort(self.curvatures), k_all) - len(self.curvatures) // 2))
        state = np.array([0.0, 0.0, 0.0, float(v0)])
        tokens = np.empty(self.n_tokens, dtype=np.int64)
        for i in range(self.n_tokens):
            xy, finals = self.rollout(np.broadcast_to(state, (V, 4)), a_all, k_all, n)
            err = ((xy - future_xy[i * n:(i + 1) * n]) ** 2).sum(axis=(-1, -2)) + neutral
            if lookahead and i + 1 < self.n_tokens:  # for the 24 best first tokens only (the rest cannot win)
                top = np.argsort(err, kind="stable")[:24]
                xy2, _ = self.rollout(np.repeat(finals[top], V, axis=0), np.tile(a_all, len(top)),
                                      np.tile(k_all, len(top)), n)
                err2 = ((xy2 - future_xy[(i + 1) * n:(i + 2) * n]) ** 2).sum(axis=(-1, -2)).reshape(len(top), V)
                best = int(top[np.argmin(err[top] + err2.min(axis=1))])
            else:
                best = int(np.argmin(err))
            tokens[i] = best
            state = finals[best]
        return tokens


def speed_at_t0(past_xy: np.ndarray, dt_s: float = 0.1) -> float:
    """Speed (m/s) from the last two past waypoints (past_xy (P+1, 2), the last one is t0)."""
    return float(np.linalg.norm(past_xy[-1] - past_xy[-2]) / dt_s)
