#!/usr/bin/env python3
"""Design the balancing + tracking gains and report the discrete closed loop.

Designs the cascade gains with ``ballbot_rt.gains.design.design_lqr`` (discrete LQR at
the configured rate on the delay- and current-lag-augmented plant, integral action on the
ball angle, restricted to the PID structure and optimised over the nominal and the ±20 %
mass/inertia plants; the design keeps the conservative one-cycle command delay, the bound
for any robot), then prints for the designed *and* the committed YAML gains, at 500 Hz
and 1 kHz, with the configured SYNC → command delay ``sim.command_delay_s`` (the margins
the robot has) and with one full cycle (the bound): the gains, the state-feedback
equivalent, closed-loop eigenvalues, gain margins (lower and upper), phase, delay and disk
margins, and the worst spectral radius under ±20 % mass/inertia mismatch.

``--check`` adds the nonlinear checks of ``gains/verify.py`` for the committed gains
(2° initial tilt, 60 s of balancing with IMU noise, the paper's 1 m sech plan with Coulomb
friction, nominal and mismatched). ``--write YAML`` puts the designed kp/ki/kd into the
``control.balance`` / ``control.tracking`` blocks of that file (comments kept; validated,
then replaced atomically).

Usage: ``.venv/bin/python tools/design_gains.py [--hw FILE] [--check] [--write YAML]``
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ballbot_rt.cli.common import ArgumentParser, run_main
from ballbot_rt.config import HwConfig, PidGains, load_config, resolve_command_delay_s
from ballbot_rt.control.laws import ControlParams
from ballbot_rt.errors import ConfigError
from ballbot_rt.fileio import atomic_path
from ballbot_rt.gains import design, verify

RATES_HZ = (500.0, 1000.0)
GAIN_KEYS = ("kp", "ki", "kd")
SIGNIFICANT = 5  # digits written to the YAML


def designed_gains(cfg: HwConfig) -> tuple[design.LqrDesign, PidGains, PidGains]:
    m = cfg.model
    des = design.design_lqr(
        m,
        cfg.control.rate_hz,
        design.COMMITTED_WEIGHTS,
        delay_cycles=1,
        current_lag_s=cfg.drive.current_lag_s,
        robust_models=design.mismatch_corners(m),
    )
    bal, trk = design.cascade_from_state_feedback(
        des.state_feedback, m.l_com_m, cfg.control.balance, cfg.control.tracking
    )
    return des, _rounded(bal), _rounded(trk)


def _round_sig(x: float, digits: int = SIGNIFICANT) -> float:
    return 0.0 if x == 0.0 else float(f"{x:.{digits}g}")


def _rounded(g: PidGains) -> PidGains:
    return dataclasses.replace(g, kp=_round_sig(g.kp), ki=_round_sig(g.ki), kd=_round_sig(g.kd))


def report_loop(label: str, cfg: HwConfig, params: ControlParams) -> None:
    sf = design.state_feedback_from_cascade(params.balance, params.tracking, params.l_com_m)
    b, t = params.balance, params.tracking
    print(f"\n== {label}")
    print(
        f"   balance  kp {b.kp:.6g}  ki {b.ki:.6g}  kd {b.kd:.6g}   (derivative on {b.derivative_on})"
    )
    print(
        f"   tracking kp {t.kp:.6g}  ki {t.ki:.6g}  kd {t.kd:.6g}   (derivative on {t.derivative_on})"
    )
    print(
        f"   state feedback τ = {sf.k_theta:.4g} θ + {sf.k_phi:.4g} φ + {sf.k_dtheta:.4g} θ̇ "
        f"+ {sf.k_dphi:.4g} φ̇ + {sf.k_int:.4g} ∫θ   [N·m, rad, s]"
    )
    cases = [
        (rate, delay_s, what)
        for rate in RATES_HZ
        for delay_s, what in (
            (resolve_command_delay_s(cfg.sim.command_delay_s, 1.0 / rate), "sim.command_delay_s"),
            (1.0 / rate, "one cycle"),
        )
    ]
    for rate, delay_s, what in cases:
        p = dataclasses.replace(params, rate_hz=rate)
        rep = design.evaluate_loop(
            p, cfg.model, delay_s=delay_s, current_lag_s=cfg.drive.current_lag_s
        )
        m = rep.margins
        slow = rep.s_plane_eigenvalues
        slow = slow[np.abs(slow) < 100.0]
        eig = ", ".join(f"{z.real:.3f}{z.imag:+.3f}j" for z in slow)
        print(
            f"   -- {rate:.0f} Hz, command delay {delay_s * 1e3:g} ms ({what}), current lag "
            f"{cfg.drive.current_lag_s * 1e3:g} ms"
        )
        print(
            f"      stable {m.stable} (spectral radius {m.spectral_radius:.6f}); "
            f"open-loop unstable poles {m.open_loop_unstable_poles}"
        )
        print(f"      slow closed-loop eigenvalues, ln(z)/T [1/s]: {eig}")
        print(
            f"      gain margin {m.gain_margin_low_db:+.2f} dB / {m.gain_margin_high_db:+.2f} dB "
            f"(×{m.gain_margin_low:.3f} … ×{m.gain_margin_high:.2f}); phase margin "
            f"{m.phase_margin_deg:.1f}° at {', '.join(f'{w:.2f}' for w in m.gain_crossovers_radps)} rad/s; "
            f"delay margin {m.delay_margin_s * 1e3:.1f} ms"
        )
        print(
            f"      disk margin α {m.disk_alpha:.3f}: gain ×{m.disk_gain_low:.3f} … "
            f"×{m.disk_gain_high:.3f}, phase ±{m.disk_phase_margin_deg:.1f}° simultaneously"
        )
        print(
            f"      ±{rep.mismatch_fraction:.0%} mass/inertia: worst spectral radius "
            f"{rep.mismatch_spectral_radius:.6f} (stable: {rep.mismatch_spectral_radius < 1.0})"
        )


def nonlinear_checks(cfg: HwConfig, params: ControlParams) -> None:
    m = cfg.model
    lag = cfg.drive.current_lag_s
    eps = cfg.sim.coulomb_smoothing_radps
    noise = {
        "imu_noise_rad": math.radians(cfg.sim.imu_noise_deg),
        "rate_noise_radps": math.radians(cfg.sim.imu_rate_noise_dps),
    }
    print(
        f"\n== nonlinear checks (committed gains, {params.rate_hz:.0f} Hz, one-cycle delay, "
        f"Coulomb {m.d_coulomb_nm} N·m smoothed over {eps} rad/s, current lag {lag * 1e3:g} ms)"
    )
    run = verify.simulate_plane(
        m, params, 10.0, phi0_rad=math.radians(2.0), current_lag_s=lag, coulomb_smoothing_radps=eps
    )
    print(
        f"   2° initial tilt: peak current {run.peak_current_a:.2f} A (limit "
        f"{params.current_limit_a:.1f} A); |φ| after 5 s ≤ "
        f"{math.degrees(np.abs(run.phi[round(5 * params.rate_hz) :]).max()):.3f}°; ball travel "
        f"{100 * (run.pos_m.max() - run.pos_m.min()):.1f} cm"
    )
    run = verify.simulate_plane(
        m, params, 60.0, current_lag_s=lag, coulomb_smoothing_radps=eps, seed=1, **noise
    )
    print(
        f"   60 s balance with IMU noise: max |x| {100 * np.abs(run.pos_m).max():.2f} cm, "
        f"current rms {np.sqrt(np.mean(run.current_a**2)):.2f} A"
    )
    t_f = verify.PAPER_T_F_S
    ref = verify.sech_reference(m, params.rate_hz, t_end_s=t_f + 5.0)
    for label, plant in (
        ("nominal", m),
        ("mass 0.8, inertia 1.2", m.scaled(mass=0.8, inertia=1.2)),
        ("mass 1.2, inertia 0.8", m.scaled(mass=1.2, inertia=0.8)),
    ):
        run = verify.simulate_plane(
            plant,
            params,
            t_f + 5.0,
            reference=ref,
            current_lag_s=lag,
            coulomb_smoothing_radps=eps,
            **noise,
        )
        e = run.tracking_error_m
        print(
            f"   1 m sech plan (Eq. 9, {verify.PAPER_PHI_A1_DEG}°/{verify.PAPER_PHI_A2_DEG}°, "
            f"t_f {t_f} s), {label}: max tracking error {100 * np.abs(e).max():.2f} cm, "
            f"final error (t_f + 5 s) {100 * abs(e[-1]):.2f} cm, peak tilt "
            f"{math.degrees(np.abs(run.phi).max()):.3f}°, peak current {run.peak_current_a:.2f} A"
        )


def write_gains(path: Path, balance: PidGains, tracking: PidGains) -> None:
    """Replace kp/ki/kd in control.balance / control.tracking of ``path``, atomically."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read ({exc.strerror})") from None
    new = set_gains_in_yaml(text, str(path), {"balance": balance, "tracking": tracking})
    with atomic_path(path) as tmp:
        tmp.write_text(new, encoding="utf-8")
        load_config(tmp)  # never install a file that does not validate


def set_gains_in_yaml(text: str, source: str, blocks: dict[str, PidGains]) -> str:
    """Text edit of the gain lines (keeps comments and layout)."""
    lines = text.splitlines(keepends=True)
    in_control = False
    block: str | None = None
    block_indent = -1
    done: set[tuple[str, str]] = set()
    for i, line in enumerate(lines):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        indent = len(line) - len(line.lstrip(" "))
        if indent == 0:
            in_control = stripped.startswith("control:")
            block = None
            continue
        if not in_control:
            continue
        m = re.match(r"(\w+):", stripped)
        if m is None:
            continue
        if block is not None and indent <= block_indent:
            block = None
        if block is None and m.group(1) in blocks:
            block, block_indent = m.group(1), indent
            continue
        if block is not None and m.group(1) in GAIN_KEYS:
            value = getattr(blocks[block], m.group(1))
            lines[i] = re.sub(
                r"^(\s*\w+:\s*)([^\s#]+)", lambda mm, v=value: f"{mm.group(1)}{v!r}", line
            )
            done.add((block, m.group(1)))
    missing = [f"control.{b}.{k}" for b in blocks for k in GAIN_KEYS if (b, k) not in done]
    if missing:
        raise ConfigError(source, missing[0], "key not found; cannot write the designed gains")
    return "".join(lines)


def _main(argv: Sequence[str] | None) -> int:
    ap = ArgumentParser(prog="design_gains.py", description=__doc__.splitlines()[0])
    ap.add_argument("--hw", type=Path, default=None, help="hardware YAML (default: the repo's)")
    ap.add_argument("--check", action="store_true", help="also run the nonlinear checks")
    ap.add_argument("--write", type=Path, metavar="YAML", help="write the designed gains here")
    args = ap.parse_args(argv)
    cfg = load_config(args.hw)
    des, bal, trk = designed_gains(cfg)
    w = des.weights
    print(
        f"design: discrete LQR at {des.rate_hz:g} Hz, delay {des.delay_cycles} cycle (the bound), current "
        f"lag {des.current_lag_s * 1e3:g} ms, {des.n_models} plants (nominal + ±20 % mass/inertia)"
    )
    print(
        f"   weights (Bryson sizes): position {w.pos_m * 1e3:g} mm, tilt "
        f"{math.degrees(w.tilt_rad):g}°, speed {w.vel_mps:g} m/s, tilt rate "
        f"{math.degrees(w.tilt_rate_radps):g}°/s, ∫position {w.int_ms * 1e3 if w.int_ms else 0:g} "
        f"mm·s, torque {w.torque_nm:g} N·m"
    )
    print(
        f"   cost: unconstrained LQR {des.cost_full:.6g}, cascade-structured "
        f"{des.cost_structured:.6g} (+{100 * (des.cost_structured / des.cost_full - 1):.2f} %)"
    )
    committed = ControlParams.from_config(cfg)
    report_loop("designed gains", cfg, committed.with_gains(bal, trk))
    report_loop(f"committed gains ({cfg.source})", cfg, committed)
    if args.check:
        nonlinear_checks(cfg, committed)
    if args.write is not None:
        write_gains(args.write, bal, trk)
        print(f"\nwrote the designed gains into {args.write}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
