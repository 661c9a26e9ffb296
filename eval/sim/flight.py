"""A simulated hexacopter flight over a generated city: mission planning and the time-ordered record stream.

World frame: ENU, origin at the body (IMU) position at t = 0, which is the start of a ``hover_s`` static hover
``start_altitude_m`` above a street intersection; the city's ground is the plane ``z = -start_altitude_m``.
Sim time t (float s) maps to stamps as ``t_ns = start_time_ns + round(t * 1e9)``.

Mission: a random walk along the street centre lines (legs of 1-3 blocks, cruise speed and altitude drawn per leg),
corners taken at ``corner_speed_mps``, longitudinal acceleration limited by a forward/backward pass over arc
length; yaw follows the route heading, rate-limited. Position and yaw are sampled at the knots of quintic
B-splines (see :mod:`eval.sim.trajectory`), so the motion is smooth, limits hold by construction, and the hover at
the start is exactly static (the IMU reads exactly gravity there). Stress segments (config): yaw spins added on top
of the heading, a LIDAR blackout (no sweep overlaps it), and an out-and-back excursion over the open field south
of the city at ``feature_poor_altitude_m`` (where only the lowest beams reach the flat ground).

Streams (one ``numpy.random.SeedSequence`` child per stream, so toggling the camera changes no other stream; every
stream draws its random numbers in time order, so a shorter flight is exactly the start of a longer one):
IMU at ``imu_rate_hz``; truth body pose at ``truth_rate_hz``; LIDAR sweeps back to back from t = 0 stamped at
their start; GNSS at 5 Hz (antenna lever arm, WGS-84 via pymap3d); intruder truth; camera frames when enabled.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from eval.sim.camera import pixel_rays_cam, render
from eval.sim.config import FlightConfig
from eval.sim.imu import ImuSimulator, ideal_imu
from eval.sim.lidar import simulate_sweep, sweep_pattern
from eval.sim.raycast import FlatGround, MovingBox
from eval.sim.scene import City, Scene, build_city
from eval.sim.trajectory import FlatTrajectory, greville_times, uniform_bspline
from hw.records import GnssFix, ImuSample, PoseStamped, Record

__all__ = ["FlightPlan", "plan_flight", "simulate_flight"]

KNOT_DT_S = 0.4  # B-spline knot spacing: corners and accelerations are smoothed over ~6 knots = 2.4 s
CHUNK_S = 1.0
_STREAMS = ("scene", "route", "lidar", "imu", "gnss", "intruder", "camera", "spare")


@dataclass
class FlightPlan:
    """Everything a flight is made of; ``simulate_flight`` only samples it."""

    cfg: FlightConfig
    scene: Scene
    city: City
    trajectory: FlatTrajectory
    origin_city_m: np.ndarray  # world origin in city coordinates
    intruder_pose_fn: object | None
    segments: dict[str, tuple[float, float]] = field(default_factory=dict)  # stress windows, sim seconds
    waypoints_world_m: np.ndarray | None = None

    def T_world_lidar(self, t_s: np.ndarray) -> np.ndarray:
        return self.trajectory.poses(t_s) @ self.cfg.rig.T_body_lidar


def _route(cfg: FlightConfig, city: City, rng: np.random.Generator):
    """Waypoints (city frame, m) and leg speeds of a random walk over the street grid."""
    nx, ny = len(city.xs), len(city.ys)
    i, j = int(rng.integers(1, nx - 1)), int(rng.integers(1, ny - 1))
    if cfg.stress.feature_poor:
        j = 1  # start one block from the field so that the excursion can happen early in a short flight
    verts = [(city.xs[i], city.ys[j], cfg.start_altitude_m)]
    speeds: list[float] = []
    dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)]
    heading = dirs[int(rng.integers(4))]
    t_est = cfg.hover_s
    pending = cfg.stress.feature_poor
    lo, hi = cfg.altitude_range_m
    vmax = cfg.speed_range_mps[1]
    pitch = float(city.xs[1] - city.xs[0])
    t_move = cfg.hover_s + 3 * KNOT_DT_S
    while t_est < cfg.duration_s + 30.0:
        if pending:
            # Time at the current intersection from the real speed profile of the route so far.
            tv = _timing(cfg, np.array(verts), np.array(speeds), t_move)[1][-1] if speeds else t_move
            edge = city.ys[0] - city.street_width_m / 2
            approach = (city.ys[j] - city.ys[0]) + (city.ys[0] - edge) + 80.0
            slack = cfg.stress.feature_poor_start_s - (tv + approach / vmax + 3.0)
            if slack < pitch / vmax + 6.0:  # one more block would make the excursion late: go now
                # Fly the approach just fast enough to be 80 m out over the field at feature_poor_start_s.
                v_app = float(np.clip(approach / max(approach / vmax + max(slack, 0.0), 1e-3),
                                      cfg.speed_range_mps[0], vmax))
                if j > 0:
                    j = 0
                    verts.append((city.xs[i], city.ys[0], float(rng.uniform(lo, hi))))
                    speeds.append(v_app)
                out = 80.0 + vmax * cfg.stress.feature_poor_duration_s / 2
                verts.append((city.xs[i], edge - 80.0, cfg.stress.feature_poor_altitude_m))
                speeds.append(v_app)
                verts.append((city.xs[i], edge - out, cfg.stress.feature_poor_altitude_m))
                speeds.append(vmax)
                verts.append((city.xs[i], city.ys[0], float(rng.uniform(lo, hi))))
                speeds.append(vmax)
                t_est = tv + approach / v_app + 2 * (out - 80.0) / vmax + (out + 12.0) / vmax + 12.0
                heading = (0, 1)
                pending = False
                continue
        options = [d for d in dirs if d != (-heading[0], -heading[1])]
        rng.shuffle(options)
        for d in options:
            # While the field excursion is pending, one block at a time so that it can start on time.
            n_blocks = 1 if pending else int(rng.integers(1, 4))
            i2 = min(max(i + d[0] * n_blocks, 0), nx - 1)
            j2 = min(max(j + d[1] * n_blocks, 0), ny - 1)
            if (i2, j2) != (i, j):
                break
        else:  # only a U-turn is left (a dead end cannot happen on a grid, kept for safety)
            d = (-heading[0], -heading[1])
            i2, j2 = min(max(i + d[0], 0), nx - 1), min(max(j + d[1], 0), ny - 1)
        v = float(rng.uniform(*cfg.speed_range_mps))
        verts.append((city.xs[i2], city.ys[j2], float(rng.uniform(lo, hi))))
        speeds.append(v)
        t_est += math.dist(verts[-1][:2], verts[-2][:2]) / v + 3.0
        i, j, heading = i2, j2, d
    return np.array(verts, float), np.array(speeds)


def _timing(cfg: FlightConfig, verts: np.ndarray, speeds: np.ndarray, t_move_s: float):
    """Arc length (m) against time (s) along the polyline under speed, corner and acceleration limits."""
    seg = np.diff(verts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    s_vert = np.concatenate([[0.0], np.cumsum(seg_len)])
    ds = 0.25
    s = np.arange(0.0, s_vert[-1] + ds, ds)
    leg = np.clip(np.searchsorted(s_vert, s, side="right") - 1, 0, len(seg_len) - 1)
    vmax = speeds[leg].copy()
    hd = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs((np.diff(hd) + np.pi) % (2 * np.pi) - np.pi)
    for k in range(1, len(verts) - 1):
        lim = cfg.corner_speed_mps if turn[k - 1] > math.radians(20) else min(speeds[k - 1], speeds[k])
        vmax[np.abs(s - s_vert[k]) <= ds] = lim
    vmax[0] = 0.0
    v = vmax.copy()
    a2 = 2.0 * cfg.max_accel_mps2 * ds
    for k in range(1, len(s)):  # planning, not a hot path: one pass over ~4 samples per metre
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + a2))
    for k in range(len(s) - 2, -1, -1):
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + a2))
    v[0] = 0.0
    dt = ds / np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
    t = t_move_s + np.concatenate([[0.0], np.cumsum(dt)])
    return s, t, s_vert, hd


def _rate_limited(target: np.ndarray, max_step: float, start: float) -> np.ndarray:
    out = np.empty_like(target)
    cur = start
    for k, tg in enumerate(target):
        cur = cur + float(np.clip((tg - cur + np.pi) % (2 * np.pi) - np.pi, -max_step, max_step))
        out[k] = cur
    return out


def plan_flight(cfg: FlightConfig) -> FlightPlan:
    """Generate the city, the mission and the intruder's path for ``cfg`` (deterministic per ``cfg.seed``)."""
    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(8)),
                    strict=True))
    city = build_city(cfg.city, rngs["scene"])
    verts, speeds = _route(cfg, city, rngs["route"])
    t_move = cfg.hover_s + 3 * KNOT_DT_S  # see trajectory: the spline is static up to hover_s exactly
    s_arr, t_arr, s_vert, hd = _timing(cfg, verts, speeds, t_move)
    # The route is planned past the end: the intruder flies it up to max_time_shift_s ahead of the ownship.
    t_end = cfg.duration_s + cfg.intruder_cfg.max_time_shift_s + 4.0
    n = int(math.ceil(t_end / KNOT_DT_S)) + 6
    xi = greville_times(n, KNOT_DT_S)
    s_xi = np.interp(xi, t_arr, s_arr, left=0.0, right=s_arr[-1])
    pos_city = np.column_stack([np.interp(s_xi, s_vert, verts[:, k]) for k in range(3)])
    origin = verts[0].copy()
    leg = np.clip(np.searchsorted(s_vert, s_xi, side="right") - 1, 0, len(hd) - 1)
    yaw_base = _rate_limited(hd[leg], math.radians(cfg.max_yaw_rate_dps) * KNOT_DT_S, float(hd[0]))
    yaw = yaw_base.copy()
    segments: dict[str, tuple[float, float]] = {}
    st = cfg.stress
    if st.spins:
        dur = st.spin_turns * 360.0 / st.spin_rate_dps
        yaw += np.clip((xi - st.spin_start_s) * math.radians(st.spin_rate_dps), 0.0, st.spin_turns * 2 * np.pi)
        segments["spins"] = (st.spin_start_s, st.spin_start_s + dur)
    if st.blackout:
        segments["blackout"] = (st.blackout_start_s, st.blackout_start_s + st.blackout_duration_s)
    traj = FlatTrajectory(
        uniform_bspline(pos_city - origin, KNOT_DT_S), uniform_bspline(yaw, KNOT_DT_S), cfg.rig.gravity_mps2
    )
    yaw_route = uniform_bspline(yaw_base, KNOT_DT_S)
    if st.feature_poor:
        ts = np.arange(0.0, cfg.duration_s, 0.1)
        far = (traj.position(ts)[:, 1] + origin[1]) < city.ys[0] - city.street_width_m / 2 - 80.0
        if np.any(far):
            segments["feature_poor"] = (float(ts[far][0]), float(ts[far][-1]))
    intruder = None
    pose_fn = None
    if cfg.intruder:
        pose_fn = _intruder_path(cfg, traj, yaw_route, rngs["intruder"])
        ic = cfg.intruder_cfg
        intruder = MovingBox(np.array([ic.span_m / 2, ic.span_m / 2, ic.height_m / 2]), pose_fn)
    scene = city.builder.build(FlatGround(-origin[2]), seed=cfg.seed, intruder=intruder, offset_m=origin)
    return FlightPlan(cfg, scene, city, traj, origin, pose_fn, segments, verts - origin)


def _intruder_path(cfg: FlightConfig, traj: FlatTrajectory, yaw_route, rng: np.random.Generator):
    """The intruder flies the ownship's route shifted in time by tau(t) (|d tau/dt| <= 1.5, so it overtakes, falls
    back and meets the ownship head-on) and offset sideways/vertically by 2-5 m (so it passes, never collides).

    Its pose is a function of time only, evaluated at each LIDAR firing time by the ray caster."""
    ic = cfg.intruder_cfg
    if ic.hover_at_lidar_m is not None:
        T_wl = traj.poses(np.zeros(1))[0] @ cfg.rig.T_body_lidar
        p_fix = T_wl[:3, :3] @ np.asarray(ic.hover_at_lidar_m, dtype=float) + T_wl[:3, 3]
        R_fix = T_wl[:3, :3].copy()

        def hover_fn(t_s):
            n_t = np.atleast_1d(np.asarray(t_s, float)).size
            return np.broadcast_to(R_fix, (n_t, 3, 3)).copy(), np.broadcast_to(p_fix, (n_t, 3)).copy()

        return hover_fn
    dt = 2.0
    n = int(math.ceil((cfg.duration_s + 4.0) / dt)) + 6
    # tau oscillates, so the intruder alternately overtakes from behind and comes head-on from ahead, passing the
    # ownship (tau = 0) about every half period; |d tau/dt| = 2 pi A / P <= 1.5 keeps its speed plausible.
    amp = rng.uniform(0.6, 1.0) * ic.max_time_shift_s
    period = max(rng.uniform(35.0, 60.0), 2 * np.pi * amp / 1.5)
    tau = amp * np.sin(2 * np.pi * greville_times(n, dt) / period + rng.uniform(0, 2 * np.pi))
    # One (n, 2) draw: numpy fills it row by row, so a shorter flight gets the same first samples (prefix-stable).
    u = rng.uniform(0.0, 1.0, (n, 2))
    ang = np.cumsum(1.6 * u[:, 0] - 0.8) + 2 * np.pi * (0.5 + 0.5 * math.sin(amp + period))
    mag = ic.min_miss_m + (ic.max_offset_m - ic.min_miss_m) * u[:, 1]
    # The B-spline of tau (control points within +-max shift) and of the offset stay within their hulls.
    s_tau = uniform_bspline(tau, dt)
    s_off = uniform_bspline(np.column_stack([mag * np.cos(ang), mag * np.sin(ang)]), dt)
    lo, hi = traj.t_start_s, traj.t_end_s

    def pose_fn(t_s):
        t = np.clip(np.atleast_1d(np.asarray(t_s, float)), 0.0, cfg.duration_s + 2.0)
        tq = np.clip(t + s_tau(t), lo, hi)
        p = traj.position(tq)
        psi = yaw_route(tq)
        off = s_off(t)
        # Scale the offset so that its norm never drops below the minimum miss distance.
        nrm = np.linalg.norm(off, axis=1, keepdims=True)
        off = off * np.maximum(1.0, ic.min_miss_m / np.maximum(nrm, 1e-9))
        c, s = np.cos(psi), np.sin(psi)
        p = p + np.column_stack([-s * off[:, 0], c * off[:, 0], off[:, 1]])
        R = np.zeros((t.size, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        return R, p

    return pose_fn


def _pose_records(t_ns: np.ndarray, T: np.ndarray, child: str) -> list[PoseStamped]:
    return [PoseStamped(int(a), b, child) for a, b in zip(t_ns, T, strict=True)]


def _kind_order(rec: Record) -> int:
    return {ImuSample: 0, PoseStamped: 1, GnssFix: 2}.get(type(rec), 3)


def simulate_flight(cfg: FlightConfig, plan: FlightPlan | None = None) -> Iterator[Record]:
    """Yield the flight's records in time order (ties: IMU, truth, GNSS, then LIDAR and camera).

    Streams: ImuSample ("imu"), PoseStamped body truth ("body") and intruder truth ("intruder"), GnssFix, LidarScan
    (lidar frame, stamped at sweep start), CameraFrame when ``cfg.camera``. Everything with t < duration_s.
    """
    import pymap3d

    plan = plan_flight(cfg) if plan is None else plan
    rngs = dict(zip(_STREAMS, (np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(8)),
                    strict=True))
    rig = cfg.rig
    traj = plan.trajectory
    imu = ImuSimulator(rig.imu, cfg.imu_rate_hz, rngs["imu"] if cfg.imu_noise else None)
    R_body_imu = rig.T_body_imu[:3, :3]
    pattern = sweep_pattern(rig.lidar)
    period_s = pattern.period_ns * 1e-9
    T_body_lidar, T_body_cam = rig.T_body_lidar, rig.T_body_cam
    lever = np.asarray(rig.gnss_lever_arm_m, float)
    g = cfg.gnss
    cov = np.diag([g.sigma_horizontal_m**2, g.sigma_horizontal_m**2, g.sigma_vertical_m**2])
    rays_cam = pixel_rays_cam(rig.camera) if cfg.camera else None
    t0 = cfg.start_time_ns
    black = plan.segments.get("blackout")
    lidar_rng = rngs["lidar"] if cfg.lidar_noise else None

    def stamps(rate_hz: float, a: float, b: float) -> np.ndarray:
        k = np.arange(math.ceil(a * rate_hz - 1e-9), math.ceil(b * rate_hz - 1e-9))
        return k / rate_hz

    def ns(t_s: np.ndarray) -> np.ndarray:
        return t0 + np.round(np.asarray(t_s) * 1e9).astype(np.int64)

    n_chunks = int(math.ceil(cfg.duration_s / CHUNK_S))
    for c in range(n_chunks):
        a, b = c * CHUNK_S, min((c + 1) * CHUNK_S, cfg.duration_s)
        out: list[Record] = []
        ti = stamps(cfg.imu_rate_hz, a, b)
        if ti.size:
            st = traj.state(ti)
            acc, gyr = ideal_imu(st.specific_force_body_mps2, st.omega_body_radps, R_body_imu)
            acc, gyr, _, _ = imu.apply(acc, gyr)
            out += [ImuSample(int(k), x, w) for k, x, w in zip(ns(ti), acc, gyr, strict=True)]
        tt = stamps(cfg.truth_rate_hz, a, b)
        if tt.size:
            out += _pose_records(ns(tt), traj.poses(tt), "body")
        if plan.intruder_pose_fn is not None:
            tq = stamps(cfg.intruder_cfg.truth_rate_hz, a, b)
            if tq.size:
                R, p = plan.intruder_pose_fn(tq)
                T = np.zeros((tq.size, 4, 4))
                T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
                out += _pose_records(ns(tq), T, "intruder")
        tg = stamps(g.rate_hz, a, b)
        if tg.size:
            st = traj.state(tg)
            ant = st.p_m + np.einsum("nij,j->ni", st.R_world_body, lever)
            noise = rngs["gnss"].normal(0.0, 1.0, ant.shape) * [g.sigma_horizontal_m, g.sigma_horizontal_m,
                                                               g.sigma_vertical_m]
            e, n_, u = (ant + noise).T
            lat, lon, alt = pymap3d.enu2geodetic(e, n_, u, g.origin_lat_deg, g.origin_lon_deg, g.origin_alt_m)
            out += [GnssFix(int(k), float(la), float(lo), float(al), cov)
                    for k, la, lo, al in zip(ns(tg), np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt),
                                             strict=True)]
        for ts in stamps(1.0 / period_s, a, b) if cfg.lidar else ():
            if ts + period_s > cfg.duration_s + 1e-9:
                continue
            if black is not None and ts < black[1] and ts + period_s > black[0]:
                continue
            t_ns = int(ns(ts))
            # Exact stamps: per-point sim times are derived from the integer stamp plus integer offsets.
            t_start = (t_ns - t0) * 1e-9
            out.append(simulate_sweep(plan.scene, pattern, rig.lidar, t_start, t_ns,
                                      lambda q: traj.poses(q) @ T_body_lidar, lidar_rng))
        if cfg.camera:
            for tc in stamps(rig.camera.rate_hz, a, b):
                T_wc = traj.poses(tc)[0] @ T_body_cam
                out.append(render(plan.scene, rig.camera, T_wc, float(tc), int(ns(tc)), rays_cam))
        out.sort(key=lambda r: (r.t_ns, _kind_order(r)))
        yield from out
