"""The brain's parameters: gains, detection rules, thresholds (frozen, validated once)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Gains(_Frozen):
    """Observer/controller/estimator gains; K and G are scalars times the identity (paper)."""

    k_o: float = Field(5.0, gt=0, description="observer gain of (6)")
    k_c: float = Field(3.0, gt=0, description="task gain of (13)")
    K: float = Field(2.0, gt=0, description="local observer gain of (16), K = K * I_n")
    G: float = Field(0.05, gt=0, description="adaptation gain of (17), G = G * I_n")
    phi_filter_tau: float = Field(
        0.3,
        ge=0,
        description=(
            "time constant (s) of the first-order low-pass on phi_hat (docs/scheme.md §5, the noise pitfall): "
            "G^-1 = 20 passes measurement noise straight into phi_hat; 0 disables it"
        ),
    )


class Detection(_Frozen):
    """Local fault detection (t_f,i of (18)), isolation persistence (24), exclusion (IV.D)."""

    local_threshold: float = Field(
        0.015,
        gt=0,
        description=(
            "||low-passed (x_m - z)|| above this starts compensation (t_f,i); about 5 times "
            "the filtered noise for sigma = 0.01 m, local_filter_tau = 0.1 s, dt = 0.01 s"
        ),
    )
    local_filter_tau: float = Field(
        0.1, ge=0, description="low-pass (s) on x_m - z before comparing to local_threshold"
    )
    persistence_s: float = Field(
        0.5, ge=0, description="(24) must hold continuously this long before robot i isolates l"
    )
    warmup_s: float = Field(
        2.0,
        ge=0,
        description=(
            "no isolation, and no local fault detection (t_f,i), before this time: the "
            "observers' initial transients"
        ),
    )
    silence_s: float = Field(
        3.0,
        ge=0,
        description=(
            "a member not heard of for longer than this (s) is excluded as a communication "
            "fault: a hung process keeps its liveliness token, so the residuals and the "
            "token cannot see it. Heard of = directly or through the heartbeats each y_hat "
            "message carries; 0 disables it"
        ),
    )
    delta_d_max: float = Field(
        18.0, ge=0, description="Delta_{d,max}: robot i sends the reduced vector from t_d + this"
    )
    resize: Literal["paper", "immediate", "agreement"] = Field(
        "paper",
        description=(
            "'paper': keep the full vector until t_d + delta_d_max (Section IV.D); "
            "'immediate': resize at t_d, neighbours align blocks by the ids in each message; "
            "'agreement': resize once this robot has isolated l and knows every remaining "
            "member has confirmed it (verdicts ride on each y_hat message), delta_d_max "
            "only as a bound for a member that never confirms"
        ),
    )


class AnalyticThresholds(_Frozen):
    """Appendix A thresholds (28): needs k_o * lambda_min(L~*) > N/2 to exist."""

    mode: Literal["analytic"] = "analytic"
    eta_bar: float | None = Field(
        None, gt=0, description="noise bound; default 4 sigma per component, as a norm"
    )
    phi_d: float = Field(0.5, ge=0, description="bound on ||d phi/dt||")
    y0_bound: float | None = Field(
        None, gt=0, description="||y~*_k(0)||; default from the start area"
    )


class CalibratedThresholds(_Frozen):
    """Thresholds from fault-free seeded runs: largest residual seen times ``margin``.

    ``values[i][k]`` is robot (i+1)'s constant threshold about robot (k+1). When absent, or
    when ``fingerprint`` does not match the scenario's fault-free configuration, they are
    computed (and cached) before the run.
    """

    mode: Literal["calibrated"] = "calibrated"
    margin: float = Field(2.5, gt=1.0)
    seeds: int = Field(6, ge=1, description="number of fault-free calibration runs")
    seed_base: int = Field(10_000, ge=0, description="calibration seeds are seed_base + 0..seeds-1")
    duration: float | None = Field(
        None, gt=0, description="calibration run length (default: the scenario's)"
    )
    fingerprint: str | None = None
    values: tuple[tuple[float, ...], ...] | None = None
    floor: Literal["local", "none"] = Field(
        "local",
        description=(
            "'local': no threshold about another robot below K (local_threshold + 3 sigma_e) "
            "/ k_o, the residual a fault leaves while it is still too small for the local "
            "test (15)-(18) to compensate it (agents/thresholds.py local_floor); so a "
            "recoverable fault is compensated before any residual sees it. 'none': the "
            "calibrated values as they are"
        ),
    )
    after_resize: Literal["carry", "calibrate"] = Field(
        "carry",
        description=(
            "thresholds after a resize: 'carry' keeps the full team's (scaled with the degree "
            "after healing); 'calibrate' calibrates every team a run can reach, down to "
            "N - after_resize_depth (fault-free runs continued without each robot in turn, "
            "then without each second one; cached like the full team's)"
        ),
    )
    after_resize_depth: int = Field(
        2,
        ge=1,
        le=3,
        description=(
            "with after_resize = 'calibrate': how many robots removed one after the other "
            "still leave a team with thresholds of its own (2: every team of N - 1 and of "
            "N - 2 whose graph stays connected), never a team of fewer than 2 robots; the "
            "others carry over. Cost per seed: up to N (N - 1) ... continuations, each a "
            "shorter part of a calibration run"
        ),
    )

    def depth_for(self, robots: int) -> int:
        """How many robots removed still leave a team with its own thresholds, for a team of
        ``robots`` (0: every smaller team carries over)."""
        if self.after_resize != "calibrate":
            return 0
        return max(0, min(self.after_resize_depth, robots - 2))
