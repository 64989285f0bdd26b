"""What a vehicle broadcasts: the beacon's content (state, speed samples, GP fit, plan).

A :class:`Sender` keeps, per vehicle, what the next beacon carries: the speed samples of the
last ticks, the plan of the last tick, the sequence number, and the vehicle's Gaussian-process
fit. GP fits are due at every beacon; :class:`GPFits` fits every vehicle beaconing at the same
instant in one batched call (the fits are row-wise bit for bit, so the batch's composition never
changes a vehicle's fit).

A sender fits its GP only when it can be used (:meth:`GPFits.wanted`): a receiver of its
beacons builds predicted beliefs, or the predictions (every receiver's GP forecasts) are
recorded. A sender whose GP nobody can use (``fits_gp = False``: e.g. every receiver in the
linear baseline's ``hold`` mode) fits none: its packets carry no GP, as with
``gp.enabled = false``, and every other sender's fits are unchanged (row-wise bit for bit).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..control.base import BeliefMode, Command
from ..network.beacon import Beacon

__all__ = ["Sender", "GPFits", "readonly"]


def readonly(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only in place (beacons share their arrays with every receiver)."""
    a.setflags(write=False)
    return a


class GPFits:
    """The GP fits of a platoon: per-vehicle hyper-parameters and models, fitted in batches.

    Parameters
    ----------
    gp : cosim.config.GPConfig
        The scenario's GP section.
    step_s : float
        Spacing of the speed samples (the control period).

    Attributes
    ----------
    fits, failures : int
        Fits so far, and fits that fell back to the previous parameters.
    """

    def __init__(self, gp, step_s: float):
        self.cfg = gp
        self.step_s = step_s
        self.n_params = 3 if gp.learn_signal else 2
        self.fits = 0
        self.failures = 0
        self._due: dict[int, list[Sender]] = {}
        self._fitter = None

    @property
    def enabled(self) -> bool:
        return bool(self.cfg.enabled)

    def wanted(self, receiver_modes: Iterable[BeliefMode], predictions_recorded: bool) -> bool:
        """Whether a sender fits its GP: the GP is enabled and it can be used, i.e. a receiver
        of its beacons builds predicted beliefs (one of ``receiver_modes``, the belief modes
        of its receivers' controllers, is ``"predict"``) or the predictions are recorded."""
        return self.enabled and (predictions_recorded or "predict" in receiver_modes)

    def initial_params(self) -> tuple[float, float, float]:
        """The parameters before any fit (NaN when the GP is disabled: packets carry none)."""
        g = self.cfg
        if not g.enabled:
            return (float("nan"),) * 3
        return (g.gamma_init_s, g.noise_init_mps, g.signal_mps)

    def schedule(self, t_us: int, sender: Sender) -> None:
        """``sender`` beacons at ``t_us``: its fit is due then (fitted with the others due);
        nothing for a sender that fits no GP."""
        if sender.fits_gp:
            self._due.setdefault(t_us, []).append(sender)

    def fit_due(self, now_us: int) -> None:
        """Fit every sender due at ``now_us`` in one batch (called by the first of them)."""
        due = self._due.pop(now_us, [])
        if not due or not self.cfg.enabled:
            return
        g = self.cfg
        if self._fitter is None:
            from ..gp import GPFitter  # the GP module is only needed when the GP is on

            m = g.samples
            self._fitter = GPFitter(
                (np.arange(m, dtype=float) - (m - 1)) * self.step_s, mean=g.mean,
                learn_signal=g.learn_signal, signal_mps=g.signal_mps,
                gamma_init_s=g.gamma_init_s, noise_init_mps=g.noise_init_mps,
                gamma_bounds_s=tuple(g.gamma_bounds_s),
                noise_bounds_mps=tuple(g.noise_bounds_mps), max_iter=g.max_iter,
                gtol=g.gtol,
                **({} if g.seed_grid else {"grid_points": None}))
        n_par = self.n_params
        speeds = np.stack([s.samples for s in due])
        init = np.array([s.gp_params[:n_par] for s in due], dtype=float)
        fit = self._fitter.fit_batch(speeds, init)
        params = np.asarray(fit.params)
        for row, s in enumerate(due):
            p = params[row]
            s.gp_params = (float(p[0]), float(p[1]),
                           float(p[2]) if n_par == 3 else g.signal_mps)
            s.gp_model = fit.model(row)
            s.gp_fitted_at_us = now_us
        self.fits += len(due)
        self.failures += int(np.sum(~np.asarray(fit.ok)))


class Sender:
    """One vehicle's beacon content.

    Parameters
    ----------
    vehicle : int
        The sender's id.
    horizon_steps : int
        N (the plan has N + 1 points, k = 0..N).
    step_s : float
        The control period (spacing of the speed samples and of the plan).
    v0_mps : float
        Initial speed (the speed samples before t = 0).
    gp_fits : GPFits
        The platoon's GP fits (this sender's fit is one of its rows).
    fits_gp : bool
        Whether the sender fits (and broadcasts) its GP when the GP is enabled
        (:meth:`GPFits.wanted`); False for a sender whose GP no receiver can use: its packets
        then carry none.
    """

    def __init__(self, vehicle: int, horizon_steps: int, step_s: float, v0_mps: float,
                 gp_fits: GPFits, fits_gp: bool = True):
        self.vehicle = int(vehicle)
        self.horizon = int(horizon_steps)
        self.step_s = float(step_s)
        self.gp_fits = gp_fits
        self.fits_gp = bool(fits_gp) and gp_fits.enabled
        self.n_samples = int(gp_fits.cfg.samples)
        self.samples = readonly(np.full(self.n_samples, float(v0_mps)))
        self.plan: tuple[np.ndarray, ...] = ()
        self.last_tick_us = 0
        self.u_mps2 = 0.0
        self.seq = 0
        self.gp_params = (gp_fits.initial_params() if self.fits_gp
                          else (float("nan"),) * 3)
        self.gp_model = None
        self.gp_fitted_at_us = -1

    def initial_beacon(self, t_gen_us: int, x_m: float, v_mps: float) -> Beacon:
        """The steady-state packet every receiver holds at t = 0 (generated at ``t_gen_us``:
        the platoon was cruising at ``v_mps`` before the scenario starts)."""
        n = self.horizon + 1
        xs = x_m + self.step_s * v_mps * np.arange(n)
        g = self.gp_params
        return Beacon(sender=self.vehicle, seq=-1, t_gen_us=t_gen_us, x_m=x_m, v_mps=v_mps,
                      a_mps2=0.0, u_mps2=0.0, speed_samples_mps=self.samples,
                      sample_period_s=self.step_s, gp_gamma_s=g[0], gp_noise_mps=g[1],
                      gp_signal_mps=g[2], gp_mean=self.gp_fits.cfg.mean, plan_t_us=t_gen_us,
                      plan_x_m=readonly(xs), plan_v_mps=readonly(np.full(n, v_mps)),
                      plan_a_mps2=readonly(np.zeros(n)), plan_step_s=self.step_s)

    def after_tick(self, now_us: int, x_m: float, v_mps: float, a_mps2: float,
                   cmd: Command) -> None:
        """Take the tick's speed sample and plan (what the next beacon carries)."""
        self.u_mps2 = float(cmd.u_mps2)
        self.last_tick_us = now_us
        samples = np.empty(self.n_samples)
        samples[:-1] = self.samples[1:]
        samples[-1] = v_mps
        self.samples = readonly(samples)
        plan = np.empty((3, self.horizon + 1))
        plan[:, 0] = x_m, v_mps, a_mps2
        plan[0, 1:] = cmd.plan_x_m
        plan[1, 1:] = cmd.plan_v_mps
        plan[2, 1:] = cmd.plan_a_mps2
        readonly(plan)
        self.plan = (plan[0], plan[1], plan[2])  # views of a read-only array: read-only

    def beacon(self, now_us: int, x_m: float, v_mps: float, a_mps2: float) -> Beacon:
        """The beacon generated at ``now_us`` with the sender's state ``x_m, v_mps, a_mps2``
        (its GP is fitted first, with every other vehicle beaconing at this instant)."""
        if self.fits_gp and self.gp_fitted_at_us != now_us:
            self.gp_fits.fit_due(now_us)
        plan = self.plan
        g = self.gp_params
        pkt = Beacon(sender=self.vehicle, seq=self.seq, t_gen_us=now_us, x_m=x_m, v_mps=v_mps,
                     a_mps2=a_mps2, u_mps2=self.u_mps2, speed_samples_mps=self.samples,
                     sample_period_s=self.step_s, gp_gamma_s=g[0], gp_noise_mps=g[1],
                     gp_signal_mps=g[2], gp_mean=self.gp_fits.cfg.mean,
                     plan_t_us=self.last_tick_us, plan_x_m=plan[0], plan_v_mps=plan[1],
                     plan_a_mps2=plan[2], plan_step_s=self.step_s, gp=self.gp_model)
        self.seq += 1
        return pkt
