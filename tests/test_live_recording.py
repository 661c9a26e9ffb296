"""Live recording: ``saa live`` killed with SIGKILL loses at most the last second, and the bag replays offline into
the estimate the live localizer made."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from autopilot_sim import SimProcess, free_udp_port

from eval.config import load_config
from eval.live import TOPICS, live_nav_inputs
from eval.replay import StreamerProcess
from hw.lidar_udp import live_bag_recording
from hw.records import CameraFrame, ImuSample, LidarScan
from hw.rosbag import RosbagRecording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """Run ``saa live`` against the simulator and a replayed hover; SIGKILL it after 3 s of commanding."""
    import cv2

    tmp = tmp_path_factory.mktemp("live")
    video = tmp / "camera.avi"  # the camera: a small video file through OpenCV, played at its own 10 fps
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for k in range(900):
        w.write(np.full((48, 64, 3), k % 250, np.uint8))
    w.release()
    mport, lport, pport = free_udp_port(), free_udp_port(), free_udp_port()
    stream = StreamerProcess({"static_hover_s": 120.0}, lidar_port=lport, position_port=pport).start()
    sim = SimProcess("arducopter", mport).start()
    cfg = {  # the root configuration: the live section, and the pipeline sections shared with eval-traj
        "live": {
            "mavlink": {"url": f"udpin:127.0.0.1:{mport}"},
            "lidar": {"bind_address": "127.0.0.1", "data_port": lport, "position_port": pport},
            "vn200": {"port": stream.vn_device, "baud": 921600, "ack_timeout_s": 0.05},
            "supervisor": {"imu_timeout_s": 0.6, "lidar_timeout_s": 0.75, "startup_grace_s": 60.0},
            "pipeline": {"perception": False, "nav_max_age_s": 2.0},
            "record": {"dir": str(tmp / "run")},
            "camera": {"device": str(video), "rate_hz": 5.0},
        },
        "nav": {"smoother": {"lag_s": 2.5}},  # not the default: the recorded config must carry it to the replay
        "guidance": {"policy": "none", "nav_timeout_s": 2.0},
    }
    (tmp / "live.yaml").write_text(yaml.safe_dump(cfg))
    saa = Path(sys.executable).with_name("saa")
    log = (tmp / "live.log").open("w")
    proc = subprocess.Popen([str(saa), "live", "--config", str(tmp / "live.yaml"), "--duration", "90"],
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        t_first = None
        t_end = time.monotonic() + 75.0
        while time.monotonic() < t_end and proc.poll() is None:
            q = sim.query()
            guided = [s for s in q["setpoints"] if s[1] == "GUIDED"]
            if guided and t_first is None:
                t_first = guided[0][0]
            if t_first is not None and q["now"] - t_first > 3.0:
                break
            time.sleep(0.2)
        assert proc.poll() is None, (tmp / "live.log").read_text()
        assert t_first is not None, "saa live never commanded: " + (tmp / "live.log").read_text()
        proc.send_signal(signal.SIGKILL)  # our own child, by pid: a crash or a power cut
        t_kill = time.monotonic_ns()
        proc.wait(timeout=10)
        q = sim.query()
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
        sim.stop()
        stream.finish()
    received = [int((t + q["t0_monotonic"]) * 1e9) for t, _ in q["setpoints"]]
    return tmp / "run", t_kill, received


def test_kill_loses_at_most_the_last_second(killed_run):
    run, t_kill, received = killed_run
    bag = run / "bag"
    assert (run / "config.yaml").is_file() and not (bag / "metadata.yaml").exists()  # never closed
    recs = list(live_bag_recording(bag, kinds=["imu", "lidar", "camera"]))
    imu = [r.t_ns for r in recs if isinstance(r, ImuSample)]
    scans = [r for r in recs if isinstance(r, LidarScan)]
    frames = [r for r in recs if isinstance(r, CameraFrame)]
    # the newest record is less than a second (+ scheduling slack) older than the kill
    assert t_kill - imu[-1] <= 1.25e9
    assert t_kill - scans[-1].t_end_ns <= 1.35e9
    assert len(scans) > 20 and np.all(np.diff([s.t_ns for s in scans]) > 0)
    # the camera (on in this session) is recorded too, on the same clock, as JPEG
    assert len(frames) > 5 and frames[0].image.shape == (48, 64, 3) and t_kill - frames[-1].t_ns <= 1.5e9
    with RosbagRecording(bag, topics=[TOPICS["setpoint"], TOPICS["telemetry"]]) as jr:
        msgs = list(jr)
    sp = [m for m in msgs if m.topic == TOPICS["setpoint"]]
    tel = [m for m in msgs if m.topic == TOPICS["telemetry"]]
    # (the newest setpoint: the kill, or the last one the autopilot got if the run stopped streaming before it; on a
    # starved machine the navigation can go stale, the supervisor hold and hand over to LOITER, and stop sending)
    assert min(t_kill, received[-1]) - sp[-1].t_ns <= 1.25e9
    # every setpoint the autopilot got up to a second before the kill is in the bag, as it was sent (NED)
    assert len(sp) >= sum(1 for t in received if t < t_kill - 1.25e9)
    s = sp[-1].value
    assert s["type_mask"] == 1479 and s["frame"] == 1 and s["vn"] == s["velocity_enu"][1]
    assert any(m.value.get("mavpackettype") == "HEARTBEAT" for m in tel)


def test_bag_replays_into_the_live_estimate(killed_run):
    from saa_nav.localizer import Localizer

    run, _t_kill, _received = killed_run
    cfg = load_config(run / "config.yaml")  # the run's root config, as eval-traj would load it
    assert cfg.nav.smoother.lag_s == 2.5 and cfg.guidance.policy == "none" and not cfg.live.pipeline.perception
    bag = run / "bag"
    with RosbagRecording(bag, topics=[TOPICS["nav"]]) as jr:
        live = {m.value["t_ns"]: np.array(m.value["T_world_body"]) for m in jr}
    assert len(live) > 10
    loc = Localizer(cfg.nav, mode=cfg.live.pipeline.nav_mode)
    offline = {}
    # the inputs in the order the live localizer got them (the skipped scans left out)
    for r in live_nav_inputs(bag, cfg):
        for s in loc.process(r):
            if s.kind == "scan":
                offline[s.t_ns] = s.T_world_body
    common = sorted(set(live) & set(offline))
    # every live scan state has its offline twin at the same instant, at the same pose
    assert len(common) >= 0.9 * len(live)
    err = np.array([np.abs(live[t] - offline[t]).max() for t in common])
    # the same inputs in the same order: the same estimate, to the JSON's 1e-9 rounding
    assert np.median(err) < 1e-8 and err.max() < 1e-8, f"median {np.median(err):.3g}, largest {err.max():.3g}"


def test_eval_traj_reads_the_live_bag_with_the_run_config(killed_run, tmp_path):
    import json

    run, _t_kill, _received = killed_run
    out = tmp_path / "ev"
    saa = Path(sys.executable).with_name("saa")
    # the run folder's config.yaml is the root configuration: eval-traj takes it as it is
    r = subprocess.run([str(saa), "eval-traj", str(run / "bag"), "--config", str(run / "config.yaml"), "--out",
                        str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    # every raw stream it needs was recorded: LIDAR packets, IMU, and the GNSS fixes it judges against
    c = m["counts"]
    assert c["lidar"] > 20 and c["imu"] > 10 * c["lidar"] and m["truth"]["n_fixes"] > 5  # IMU 200 Hz, LIDAR 10 Hz
    assert m["truth"]["source"] == "gps" and np.isfinite(m["fused"]["ate_rmse_m"])
    assert load_config(out / "config.yaml") == load_config(run / "config.yaml")
