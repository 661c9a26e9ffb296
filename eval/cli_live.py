"""``saa live``, ``saa replay`` and ``saa bench live``: the companion-computer mode, streaming a recording to the
live interfaces, and the live timing benchmark."""

from __future__ import annotations

import math
import time
from pathlib import Path

import typer


def live(
    config: Path = typer.Option(None, "--config", help="Root config YAML: its live section (mavlink, lidar, vn200, "
                                "camera, record, ...) and the nav/perception/tracker/guidance sections."),
    duration: float = typer.Option(None, "--duration", help="Stop after this many seconds (default: until Ctrl-C)."),
    record: Path = typer.Option(None, "--record", help="Run folder to record into (overrides record.dir)."),
    allow_arm: bool = typer.Option(False, "--allow-arm", help="Allow the companion to arm the vehicle."),
) -> None:
    """Live mode: read the VLP-16, VN-200 (and camera), localize, track, command the autopilot over MAVLink."""
    from rich.console import Console

    from eval.config import load_config
    from eval.live import LiveApp

    cfg = load_config(config)
    lc = cfg.live
    upd: dict = {}
    if record is not None:
        upd["record"] = lc.record.model_copy(update={"dir": record})
    if allow_arm:
        upd["mavlink"] = lc.mavlink.model_copy(update={"allow_arm": True})
        upd["supervisor"] = lc.supervisor.model_copy(update={"allow_arm": True})
    if upd:
        lc = lc.model_copy(update=upd)
        cfg = cfg.model_copy(update={"live": lc})
    con = Console(stderr=True)
    con.print(f"saa live: MAVLink {lc.mavlink.url}, LIDAR {lc.lidar.bind_address}:{lc.lidar.data_port}, "
              f"VN-200 {lc.vn200.port}" + (f", recording to {lc.record.dir}" if lc.record.dir else ""))
    app = LiveApp(cfg, on_tick=_printer(con))
    with app:
        rep = app.run(duration)
    _print_report(con, rep)


def _printer(con):
    state = {"last": 0.0}

    def on_tick(app, now_ns: int) -> None:
        t = time.monotonic()
        if t - state["last"] < 1.0:
            return
        state["last"] = t
        d, s = app.last_decision, app.nav_latest
        nav = "no nav" if s is None else f"nav {s.health.value} at {s.position_m.round(2).tolist()}"
        sup = "-" if d is None else f"{d.state}: {d.action} {d.velocity_enu_mps.round(2).tolist()} ({d.reason})"
        con.print(f"[{app.link.kind} {app.link.mode}{' armed' if app.link.armed else ''}] {nav} | {sup}")

    return on_tick


def _print_report(con, rep) -> None:
    import numpy as np

    iv = rep.setpoint_intervals_s()
    con.print(f"setpoints sent: {len(rep.setpoint_t_ns)}" + (
        f", interval p99 {np.percentile(iv, 99) * 1e3:.0f} ms" if iv.size else ""))
    for t, e in rep.events:
        con.print(f"  {t * 1e-9:.3f} s  {e}")
    if rep.camera_counts or any(rep.camera_frames_skipped.values()):
        c, k = rep.camera_counts, rep.camera_frames_skipped
        con.print(f"camera confirmation: {c.get('frames', 0)} frames used ({c.get('frame_errors', 0)} refused; "
                  f"skipped: {k['size']} wrong size, {k['no_pose']} before navigation, {k['backlog']} backlog), "
                  f"{c.get('confirmed', 0)} of {c.get('judged', 0)} detections confirmed, "
                  f"{c.get('not_judged', 0)} not judged (taken by a confirmed track)")
    if rep.odometry_delay_ns:
        d = np.asarray(rep.odometry_delay_ns) * 1e-6
        con.print(f"external navigation: {d.size} ODOMETRY sent, state-to-send delay p50 {np.percentile(d, 50):.0f} "
                  f"ms, p95 {np.percentile(d, 95):.0f} ms (the autopilot's VISO_DELAY_MS / EKF2_EV_DELAY)")
    if rep.run_dir is not None:
        con.print(f"recorded: {rep.run_dir}")


def replay(
    recording: Path = typer.Argument(..., help="Recording: ROS bag / simulated flight / KITTI / .pcap / .vnbin."),
    to_live: bool = typer.Option(False, "--to-live", help="Stream to the live interfaces on this machine."),
    lidar_port: int = typer.Option(2368, "--lidar-port"),
    position_port: int = typer.Option(8308, "--position-port"),
    speed: float = typer.Option(1.0, "--speed", help="1.0 = real time."),
    duration: float = typer.Option(None, "--duration", help="Stream at most this much recording time, s."),
    device_file: Path = typer.Option(None, "--device-file", help="Write the VN-200 pty device path into this file."),
    delay: float = typer.Option(0.0, "--delay", help="Wait this long before the first packet, s."),
) -> None:
    """Stream a recording in real time: LIDAR packets as UDP to 127.0.0.1, VN-200 binary over a pseudo-terminal."""
    from rich.console import Console

    from eval.outputs import check_output_file, writing
    from eval.replay import LiveStreamer

    if not to_live:
        raise typer.BadParameter("only --to-live is supported: saa replay RECORDING --to-live")
    if not recording.exists():
        raise FileNotFoundError(f"recording not found: {recording}")
    if device_file is not None:
        check_output_file(device_file, "--device-file")  # before the pty and the sockets are opened
    if recording.suffix.lower() not in (".pcap", ".pcapng"):
        from hw.recording import open_recording

        # A recording with nothing readable fails here, in one line, before the banner names a pty to use.
        with open_recording(recording, kinds=["lidar", "imu", "gnss"]) as rec:
            next(iter(rec), None)
    con = Console(stderr=True)
    with LiveStreamer(recording, lidar_port=lidar_port, position_port=position_port, speed=speed,
                      max_duration_s=duration, start_delay_s=delay) as st:
        con.print(f"saa replay: LIDAR -> udp 127.0.0.1:{lidar_port} (position {position_port}); "
                  f"VN-200 -> {st.vn_device} (use it as vn200.port)")
        if device_file is not None:
            with writing("--device-file", device_file):
                device_file.write_text(st.vn_device or "")
        try:
            stats = st.run()
        except KeyboardInterrupt:
            stats = st.stats
    con.print(f"sent {stats.lidar_packets} LIDAR packets ({stats.scans_encoded} scans encoded), "
              f"{stats.imu_packets} IMU and {stats.gnss_packets} GNSS packets; at worst "
              f"{stats.late_s_max * 1e3:.1f} ms behind schedule ({stats.schedule_resets} stalls skipped over); "
              f"skipped: {stats.skipped.summary()}")


def bench_live(
    recording: Path = typer.Option(None, "--recording", help="Recording to replay (default: a simulated hover)."),
    autopilot: str = typer.Option("arducopter", "--autopilot", help="arducopter or px4 (the test simulator)."),
    seconds: float = typer.Option(12.0, "--seconds", help="Active commanding time per scenario, s."),
    no_perception: bool = typer.Option(False, "--no-perception", help="Run without detector and tracker."),
    record: bool = typer.Option(True, "--record/--no-record",
                                help="Record the session into a bag (in a temporary folder) as live mode does."),
    config: Path = typer.Option(None, "--config", help="Root config YAML: its pipeline sections, live.supervisor and "
                                "live.pipeline are flown; the links and drivers are the benchmark's loopback ones."),
    camera: bool = typer.Option(False, "--camera", help="Add a camera: a video of rig.camera's size played through "
                                "OpenCV as live.camera (5 fps), and (simulated hover) a drone hovering 8 m ahead; the "
                                "commanding session is flown with the frames sent to the perception worker, then with "
                                "them captured and recorded only (the baseline)."),
) -> None:
    """Live timing: setpoint interval p99, LIDAR scan -> setpoint p95, failsafe reaction, setpoints after a pilot
    mode change; against the autopilot simulator of the tests, with the full pipeline on replayed data."""
    from rich.console import Console

    from eval.config import load_config

    run_bench(Console(width=160), recording, autopilot, seconds, perception=not no_perception, record=record,
              base=load_config(config), camera=camera)


# ------------------------------------------------------------------------------------------------------ benchmark
def _test_simulator():
    """tests/autopilot_sim.py of this source tree (the benchmark flies against the tests' simulator)."""
    import importlib
    import sys

    from hw.errors import SaaError

    tests = Path(__file__).resolve().parents[1] / "tests"
    if not (tests / "autopilot_sim.py").is_file():
        raise SaaError(f"saa bench live needs the autopilot simulator {tests / 'autopilot_sim.py'} (a source checkout)")
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    return importlib.import_module("autopilot_sim")


def _pct(x, q):
    import numpy as np

    return float(np.percentile(np.asarray(x, dtype=float), q)) if len(x) else float("nan")


def _bare_loop(app, seconds: float, rate_hz: float) -> tuple[list[int], list[int]]:
    """The baseline: the same drivers and link with no pipeline: setpoints on the same grid, and one sent as soon
    as a LIDAR rotation arrives. Returns (send times, arrival -> send latencies), ns."""
    sends, lat = [], []
    period = int(1e9 / rate_hz)
    t_end = app.clock_ns() + int(seconds * 1e9)
    nxt = app.clock_ns()
    while app.clock_ns() < t_end:
        batches = app.lidar.poll_batches()
        app.vn.poll()
        app.link.tick()
        app.link.poll()
        now = app.clock_ns()
        if now >= nxt or batches:
            sp = app.link.send_velocity([0.0, 0.0, 0.0], 0.0)
            sends.append(sp.t_ns)
            lat += [sp.t_ns - b.arrival_ns for b in batches]
            if now >= nxt:
                nxt = max(nxt + period, now)
        app._wait(min(nxt, now + 5_000_000) - app.clock_ns())
    return sends, lat


def _bench_video(path: Path, width_px: int, height_px: int, seconds: float, fps: float = 5.0) -> Path:
    """A video file for ``saa bench live --camera``: ``seconds`` of one synthetic street-like frame (sky gradient,
    textured blocks for buildings, seeded) at ``fps``, MJPG, so every frame is decoded as a webcam's would be."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    img = np.empty((height_px, width_px, 3), dtype=np.uint8)
    img[:] = np.linspace(230, 150, height_px, dtype=np.uint8)[:, None, None]
    for _ in range(40):
        x0, w = int(rng.integers(0, width_px)), int(rng.integers(width_px // 40, width_px // 6))
        top = int(rng.integers(height_px // 5, height_px // 2))
        img[top:, x0:x0 + w] = rng.integers(40, 200, 3, dtype=np.uint8)
    noise = rng.normal(0.0, 6.0, img.shape)
    img = np.clip(img + noise, 0, 255).astype(np.uint8)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width_px, height_px))
    if not w.isOpened():
        from hw.errors import SaaError

        raise SaaError(f"saa bench live --camera: OpenCV cannot write the MJPG video {path}")
    for _ in range(int(seconds * fps)):
        w.write(img)
    w.release()
    return path


def run_bench(con, recording: Path | None, autopilot: str, seconds: float, perception: bool = True,
              record: bool = True, base=None, camera: bool = False) -> dict:
    """Fly the scenarios of ``saa bench live`` and print the figures; returns them (s unless named). ``record``:
    record the session into a bag in a temporary folder (removed afterwards), as every live session does.
    ``base``: the root configuration to fly (default: all defaults); its links and drivers are replaced by the
    benchmark's loopback ones. ``camera``: a synthetic video of rig.camera's size as live.camera (and, on the
    simulated hover, a drone hovering 8 m ahead); the commanding session is then flown twice, with the frames sent to
    the perception worker (the figures in ``res``) and with them only captured and recorded (the camera's baseline,
    the same figures under ``res["camera_off"]``)."""
    import os
    import shutil
    import tempfile

    import numpy as np
    from rich.table import Table

    from eval.config import LiveConfig, SaaConfig
    from eval.live import LiveApp
    from eval.replay import StreamerProcess
    from hw.errors import ConfigError
    from hw.lidar_udp import LidarUdpConfig
    from hw.mavlink import MavlinkConfig
    from hw.vn_serial import VnSerialConfig

    if autopilot not in ("arducopter", "px4"):
        raise ConfigError(f"--autopilot must be arducopter or px4, got {autopilot!r}")
    if camera and not perception:
        raise ConfigError("saa bench live: --camera needs the perception pipeline (drop --no-perception)")
    sim_mod = _test_simulator()
    load_before = os.getloadavg()
    mport, lport, pport = (sim_mod.free_udp_port() for _ in range(3))
    source = str(recording) if recording is not None else {"static_hover_s": 3600.0}
    if camera and recording is None:
        # A drone hovering 8 m ahead on the +3 deg beam: detected on every sweep, in the camera's view, so the
        # perception worker judges a detection against a frame on every scan.
        source["intruder_at_lidar_m"] = (8.0, 0.0, 8.0 * math.tan(math.radians(3.0)))
    hold_mode = "LOITER" if autopilot == "arducopter" else "AUTO.LOITER"
    start_mode = "LOITER" if autopilot == "arducopter" else "POSCTL"
    con.print(f"saa bench live: {autopilot} simulator, {'recording ' + str(recording) if recording else 'simulated hover'}"
              f" replayed in real time; starting the pipeline ...")
    stream = StreamerProcess(source, lidar_port=lport, position_port=pport).start()
    rec_dir = tmp_dir = None
    try:
        base = base if base is not None else SaaConfig()
        tmp_dir = Path(tempfile.mkdtemp(prefix="saa-bench-live-")) if (record or camera) else None
        rec_dir = tmp_dir if record else None
        cam_cfg = None
        if camera:
            from hw.camera_live import CameraLiveConfig

            cw, ch = base.rig.camera.width_px, base.rig.camera.height_px
            # long enough for every scenario (the video ends the camera's stream at its end)
            video = _bench_video(tmp_dir / "camera.avi", cw, ch, seconds * 2 + 120.0)
            cam_cfg = CameraLiveConfig(device=str(video), width_px=cw, height_px=ch, rate_hz=5.0)
            con.print(f"  camera: {video.name}, {cw}x{ch} px, 5 frames/s")
        live = LiveConfig.model_validate({
            **dict(base.live),
            "mavlink": MavlinkConfig(url=f"udpin:127.0.0.1:{mport}"),
            "lidar": LidarUdpConfig(bind_address="127.0.0.1", data_port=lport, position_port=pport),
            "vn200": VnSerialConfig(port=stream.vn_device, baud=921600, ack_timeout_s=0.05),
            "camera": cam_cfg,
            "pipeline": base.live.pipeline.model_copy(update={"perception": perception, "camera_confirm": camera}),
            "record": base.live.record.model_copy(update={"dir": None if rec_dir is None else rec_dir / "run"}),
        })
        guidance = base.guidance if perception else base.guidance.model_copy(update={"policy": "none"})
        cfg = SaaConfig(rig=base.rig, nav=base.nav, perception=base.perception, tracker=base.tracker,
                        guidance=guidance, live=live)
        app = LiveApp(cfg).open()
    except BaseException:
        stream.finish()
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)  # our own temporary folder
        raise
    sim = sim_mod.SimProcess(autopilot, mport).start()
    res: dict = {"parts": app.report.parts}

    def session(fault=None, active_s=seconds, after_s=2.5, timeout_s=60.0):
        marks: dict = {}

        def tick(a, now):
            d = a.last_decision
            marks.setdefault("t0", now)
            if "active" not in marks and d is not None and str(d.state) == "active":
                marks["active"] = now
            if "active" in marks and "fault" not in marks and now - marks["active"] > active_s * 1e9:
                if fault is not None and str(d.state) != "active":
                    # an unrelated failsafe came first (a stall on a loaded machine): not this scenario's measure
                    marks["lost"] = d.reason
                    a.stop()
                    return
                marks["fault"] = now
                marks["lidar_last"], marks["imu_last"] = a.lidar_last_ns, a.imu_last_ns
                marks["hb_last"] = a.link.last_heartbeat_ns
                if fault is not None:
                    marks["info"] = fault()
            if ("fault" in marks and now - marks["fault"] > after_s * 1e9) or now - marks["t0"] > timeout_s * 1e9:
                a.stop()
            if "fault" in marks and "nav_bad" not in marks and not a._nav_health(now)[0]:
                marks["nav_bad"] = now

        app.on_tick = tick
        rep = app.run(timeout_s, hand_over=False)  # scenarios follow each other (restore() in between)
        return rep, marks

    def restore():
        for s_ in ("lidar", "imu", "lidar_returns"):
            stream.resume(s_)
        sim.set_link(True)
        sim.pilot_set_mode(start_mode)
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end:
            app.pump(0.2)
            if app.nav_healthy_now():
                return
        app.reset_navigation()

    def faulted_session(fault, active_s, after_s, tries=3):
        """A session that reached its fault after ``active_s`` of commanding (a loaded machine can end one early
        with an unrelated failsafe: then it is flown again). Returns (report, marks) or (None, why)."""
        why = ""
        for _ in range(tries):
            rep, m = session(fault, active_s=active_s, after_s=after_s)
            if "fault" in m:
                return rep, m
            why = m.get("lost") or (rep.supervisor_history[-1][2] if rep.supervisor_history else str(rep.events[-3:]))
            con.print(f"  ended before the fault ({why}): flying it again")
            restore()
        return None, why

    def first_state(rep, state):
        return next((t for t, s_, _ in rep.supervisor_history if s_ == state), None)

    def commanding(label):
        """Session 1: commanding for ``seconds``; its figures (a loaded machine can end a session early, a stale
        estimate: then it is flown again)."""
        f: dict = {}
        for attempt in range(3):  # a loaded machine can end a session early (a stale estimate): try again
            con.print(f"{label} commanding for {seconds:g} s" + (f" (attempt {attempt + 1})" if attempt else ""))
            rep, m = session()
            t_act = next((t_ for t_, s_, _ in rep.supervisor_history if s_ == "active"), None)
            if t_act is not None:
                m.setdefault("active", t_act)
            if "active" in m and (rep.setpoint_t_ns[-1] - m["active"]) * 1e-9 > 0.5 * seconds:
                break
            con.print(f"  session ended early: {rep.supervisor_history[-1][2] if rep.supervisor_history else rep.events}")
            restore()
        if "active" not in m:
            raise ConfigError(f"the live app never took control: {rep.events}")
        t = np.array(rep.setpoint_t_ns)
        iv = np.diff(t[t >= m["active"]]) * 1e-9
        busy = np.array(rep.loop_busy_ns) * 1e-9
        f["loop_busy_p99_s"], f["loop_busy_max_s"] = _pct(busy, 99), float(busy.max()) if busy.size else np.nan
        f["loop_iterations"] = int(busy.size)
        cpu = np.array(rep.loop_cpu_ns) * 1e-9
        f["loop_cpu_p99_s"], f["loop_cpu_max_s"] = _pct(cpu, 99), float(cpu.max()) if cpu.size else np.nan
        for name, tim in (("perception", rep.perception_timing_ns), ("nav", rep.nav_timing_ns)):
            a_ = np.array(tim, dtype=float).reshape(-1, 3) * 1e-9
            f[f"{name}_wait_p95_s"], f[f"{name}_wall_p95_s"], f[f"{name}_cpu_p95_s"] = (
                _pct(a_[:, k], 95) for k in range(3))
            f[f"{name}_cpu_p50_s"] = _pct(a_[:, 2], 50)
        f["result_to_setpoint_p95_s"] = _pct([x * 1e-9 for x in rep.result_to_setpoint_ns], 95)
        f["worker_p95_s"] = _pct([(a - b) * 1e-9 for a, b in zip(rep.scan_to_setpoint_ns, rep.result_to_setpoint_ns,
                                                                   strict=True)], 95)
        f["interval_p99_s"] = _pct(iv, 99)
        f["interval_max_s"] = float(iv.max()) if iv.size else float("nan")
        lat = [x * 1e-9 for x in rep.scan_to_setpoint_ns]
        f["latency_p95_s"], f["latency_p50_s"] = _pct(lat, 95), _pct(lat, 50)
        f["latency_source"] = rep.latency_source
        f["scans"], f["nav_skipped"], f["perc_skipped"] = rep.n_scans, rep.nav_skipped_scans, \
            rep.perception_skipped_scans
        f["session1_end"] = "; ".join(r for _, s_, r in rep.supervisor_history if s_ in ("failsafe", "stopped"))
        f["session1_active_s"] = ((t[-1] if t.size else m["active"]) - m["active"]) * 1e-9
        f["camera_counts"], f["camera_skipped"] = dict(rep.camera_counts), dict(rep.camera_frames_skipped)
        return f

    try:
        res.update(commanding("[1/6]"))
        if camera:
            restore()
            app.set_camera_confirm(False)  # the camera's baseline: frames captured and recorded, not sent
            res["camera_off"] = commanding("[1/6, camera baseline: frames not sent to perception]")
            app.set_camera_confirm(True)
        restore()
        reactions = {}
        for k, (name, fault, limit) in enumerate((
            ("LIDAR silent", lambda: stream.pause("lidar"), cfg.live.supervisor.lidar_timeout_s),
            ("IMU silent", lambda: stream.pause("imu"), cfg.live.supervisor.imu_timeout_s),
            ("navigation unhealthy", lambda: stream.pause("lidar_returns"), None),
        ), start=2):
            con.print(f"[{k}/6] failsafe: {name}")
            rep, m = faulted_session(fault, active_s=1.5, after_s=3.0 if limit else 4.0)
            if rep is None:
                reactions[name] = {"cause": f"not measured: {m}", "reaction_s": float("nan"),
                                   "from_onset_s": float("nan"), "hold_mode_request_s": float("nan"),
                                   "failsafe_seen": False}
                restore()
                continue
            t_fs = first_state(rep, "failsafe")
            why = next((r for _, s_, r in rep.supervisor_history if s_ == "failsafe"), "none")
            if limit is not None:
                onset = m["lidar_last"] if name.startswith("LIDAR") else m["imu_last"]
                cond = onset + int(limit * 1e9)
            else:
                cond = m.get("nav_bad")
                onset = m.get("fault")
            hold = rep.first_hold_ns
            req = next((t_ for t_, mode in rep.mode_requests if mode == hold_mode and hold and t_ >= hold), None)
            reactions[name] = {
                "cause": why, "reaction_s": (hold - cond) * 1e-9 if hold and cond else float("nan"),
                "from_onset_s": (hold - onset) * 1e-9 if hold and onset else float("nan"),
                "hold_mode_request_s": (req - hold) * 1e-9 if req and hold else float("nan"),
                "failsafe_seen": t_fs is not None,
            }
            restore()
        con.print("[5/6] failsafe: autopilot heartbeat lost")
        rep, m = faulted_session(lambda: sim.set_link(False), active_s=1.5, after_s=3.0)
        stop = None if rep is None else first_state(rep, "stopped")
        hb_last = app.link.last_heartbeat_ns
        reactions["heartbeat lost"] = {"cause": f"not measured: {m}", "reaction_s": float("nan"),
                                       "from_onset_s": float("nan"), "hold_mode_request_s": float("nan"),
                                       "failsafe_seen": False} if rep is None else {
            "cause": next((r for _, s_, r in rep.supervisor_history if s_ == "stopped"), "none"),
            "reaction_s": (stop - hb_last - int(cfg.live.supervisor.heartbeat_timeout_s * 1e9)) * 1e-9 if stop else np.nan,
            "from_onset_s": (stop - hb_last) * 1e-9 if stop else float("nan"),
            "hold_mode_request_s": float("nan"), "failsafe_seen": stop is not None,
            "setpoints_after_stop": len([x for x in rep.setpoint_t_ns if stop and x > stop]),
        }
        res["reactions"] = reactions
        restore()
        con.print("[6/6] pilot mode change")
        rep, m = faulted_session(lambda: sim.pilot_set_mode(hold_mode), active_s=2.0, after_s=2.0)
        if rep is None:
            res["after_pilot_sent"], res["after_pilot_received"], res["pilot_seen_s"] = f"not measured: {m}", "n/a", \
                float("nan")
        else:
            stop = first_state(rep, "stopped")
            t_switch = int(m["info"] * 1e9)
            q = sim.query()
            res["after_pilot_sent"] = len([x for x in rep.setpoint_t_ns if stop and x > stop])
            res["after_pilot_received"] = len([s_ for s_ in q["setpoints"] if s_[0] + q["t0_monotonic"] > m["info"]])
            res["pilot_seen_s"] = (stop - t_switch) * 1e-9 if stop else float("nan")
        con.print("baseline: the same drivers and link, no pipeline")
        restore()
        b_send, b_lat = _bare_loop(app, min(seconds, 8.0), cfg.live.setpoint_rate_hz)
        b_iv = np.diff(np.array(b_send)) * 1e-9
        res["base_interval_p99_s"], res["base_latency_p95_s"] = _pct(b_iv, 99), _pct([x * 1e-9 for x in b_lat], 95)
    finally:
        app.close()
        sim.stop()
        stream.finish()
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)  # our own temporary folder
    load_after = os.getloadavg()

    def ms(x):
        return "n/a" if x != x else f"{x * 1e3:.0f} ms"

    def ratio(a, b):
        return "n/a" if a != a or b != b or b == 0 else f"{a / b:.2f}"

    tab = Table(title=f"saa bench live ({autopilot}; parts: {', '.join(res['parts'])})")
    for col in ("figure", "live", "target", "baseline: no pipeline", "live / baseline"):
        tab.add_column(col)
    tab.add_row("setpoint interval p99", ms(res["interval_p99_s"]), "<= 150 ms", ms(res["base_interval_p99_s"]),
                ratio(res["interval_p99_s"], res["base_interval_p99_s"]))
    tab.add_row(f"LIDAR scan arrival -> setpoint p95 ({res['latency_source']})", ms(res["latency_p95_s"]),
                "<= 100 ms", ms(res["base_latency_p95_s"]), ratio(res["latency_p95_s"], res["base_latency_p95_s"]))
    for name, r in res["reactions"].items():
        tab.add_row(f"failsafe '{name}': reaction after the limit (from the onset)",
                    f"{ms(r['reaction_s'])} ({ms(r['from_onset_s'])})", "<= 500 ms", "", "")
    tab.add_row("setpoints sent after the pilot's mode change was seen", str(res["after_pilot_sent"]), "0", "", "")
    tab.add_row("  (received by the autopilot after the switch, before its heartbeat told)",
                f"{res['after_pilot_received']} in {ms(res['pilot_seen_s'])}", "", "", "")
    con.print(tab)
    for name, r in res["reactions"].items():
        con.print(f"  {name}: {r['cause']}" + (f"; hold mode asked {ms(r['hold_mode_request_s'])} after the hold"
                                                 if r["hold_mode_request_s"] == r["hold_mode_request_s"] else ""))
    con.print(f"  session 1 latency split (p95): scan arrival -> worker result {ms(res['worker_p95_s'])}, result -> "
              f"setpoint {ms(res['result_to_setpoint_p95_s'])}; main loop busy per iteration p99 "
              f"{ms(res['loop_busy_p99_s'])}, max {ms(res['loop_busy_max_s'])} (its own CPU time p99 {ms(res['loop_cpu_p99_s'])}, "
              f"max {ms(res['loop_cpu_max_s'])}; {res['loop_iterations']} iterations)")
    for name, label in (("perception", "perception (detector, static map, tracker)"), ("nav", "localizer")):
        con.print(f"  {label} per scan (p95): queued {ms(res[f'{name}_wait_p95_s'])}, wall "
                  f"{ms(res[f'{name}_wall_p95_s'])}, CPU {ms(res[f'{name}_cpu_p95_s'])} "
                  f"(p50 {ms(res[f'{name}_cpu_p50_s'])})")
    if "camera_off" in res:
        off = res["camera_off"]
        cam = Table(title="camera: frames sent to the perception worker, against captured and recorded only "
                          "(the same app, the session flown again)")
        for col in ("figure (session 1)", "frames sent", "captured only", "sent / captured only"):
            cam.add_column(col)
        for key, label in (("perception_cpu_p95_s", "perception CPU per scan p95"),
                           ("perception_wall_p95_s", "perception wall per scan p95"),
                           ("latency_p95_s", "LIDAR scan arrival -> setpoint p95"),
                           ("interval_p99_s", "setpoint interval p99"),
                           ("loop_busy_p99_s", "main loop busy per iteration p99"),
                           ("loop_cpu_p99_s", "main loop CPU per iteration p99")):
            cam.add_row(label, ms(res[key]), ms(off[key]), ratio(res[key], off[key]))
        con.print(cam)
        c, sk = res["camera_counts"], res["camera_skipped"]
        con.print(f"  camera, frames sent: {c.get('frames', 0)} used by the worker, {c.get('frame_errors', 0)} "
                  f"refused; {c.get('judged', 0)} detections judged, {c.get('confirmed', 0)} confirmed, "
                  f"{c.get('not_judged', 0)} not judged (taken by a confirmed track); skipped by "
                  f"the loop: {sk.get('size', 0)} of another size, {sk.get('no_pose', 0)} before a pose, "
                  f"{sk.get('backlog', 0)} behind the worker")
        if not c.get("judged", 0):
            con.print("  no detection was judged: these figures are the frames' transport and bookkeeping only "
                      "(`saa bench camera` times the confirmation itself)")
    con.print(f"  recording: {'on (a bag in a temporary folder)' if record else 'off'}; load average (1, 5, 15 min) "
              f"before {', '.join(f'{x:.2f}' for x in load_before)}, after {', '.join(f'{x:.2f}' for x in load_after)} "
              f"on {os.cpu_count()} cores")
    res["load_before"], res["load_after"] = load_before, load_after
    con.print(f"  session 1: {res['scans']} scans, {res['nav_skipped']} skipped by the localizer and "
              f"{res['perc_skipped']} by perception (behind real time); p50 latency {ms(res['latency_p50_s'])}, "
              f"max interval {ms(res['interval_max_s'])}; commanded {res['session1_active_s']:.1f} s; "
              f"ended: {res['session1_end'] or 'by the benchmark, still commanding'}")
    return res


def register(app: typer.Typer) -> None:
    from eval.cli_bench import bench_app

    app.command("live")(live)
    app.command("replay")(replay)
    bench_app.command("live")(bench_live)
