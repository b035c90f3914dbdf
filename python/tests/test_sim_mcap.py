"""`chiro sim -o log.mcap` read by the peer tools: the Python `mcap` reader and the
`mcap-ros2-support` CDR decoder (which decodes every message from the schema text in the
file, so it checks chiro's ros2msg definitions and encoder independently).

The log comes from `CHIRO_SIM_MCAP` (any `chiro sim -o` log), else it is made by the built
binary (`CHIRO_BIN`, else `target/debug/chiro` or `target/release/chiro` of this checkout) as a
noise-free 2 s flight at 32x24. Without either the test is skipped and says why.
"""

import json
import math
import os
import subprocess
from collections import Counter
from pathlib import Path

import pytest

mcap_reader = pytest.importorskip("mcap.reader")
ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

REPO = Path(__file__).resolve().parents[2]
SPEED_OF_LIGHT = 299_792_458.0


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory, chiro_binary):
    given = os.environ.get("CHIRO_SIM_MCAP")
    if given:
        if not Path(given).is_file():
            pytest.fail(f"CHIRO_SIM_MCAP={given} is not a file")
        return Path(given), False
    exe = chiro_binary
    if exe is None:
        pytest.skip("no sim log: set CHIRO_SIM_MCAP, or build the binary (cargo build) or set CHIRO_BIN")
    help_text = subprocess.run([exe, "sim", "--help"], capture_output=True, text=True).stdout
    if "MCAP topics" not in help_text:
        pytest.skip(f"{exe} predates `chiro sim -o` (rebuild it)")
    out = tmp_path_factory.mktemp("sim") / "sim.mcap"
    cmd = [exe, "sim", "--duration", "2", "--resolution", "32x24", "--seed", "3", "--noise-free", "-o", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return out, True


class _RinexText:
    """chiro's raw RINEX channels (`rinex` encoding, no schema): the message is RINEX text."""

    def decoder_for(self, message_encoding, schema):
        return (lambda data: bytes(data).decode("ascii")) if message_encoding == "rinex" else None


def _read(path):
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[ros2_decoder.DecoderFactory(), _RinexText()])
        messages = [(ch.topic, schema.name if schema else None, msg.log_time, dec)
                    for schema, ch, msg, dec in reader.iter_decoded_messages()]
        attachments = {a.name: (a.media_type, bytes(a.data)) for a in reader.iter_attachments()}
        summary = reader.get_summary()
    return messages, attachments, summary


def test_every_message_decodes_and_the_truth_is_attached(sim_log):
    path, made_here = sim_log
    messages, attachments, summary = _read(path)
    counts = Counter(t for t, _, _, _ in messages)
    assert summary is not None and summary.statistics.message_count == len(messages)
    frames = counts["/camera/color/image_raw"]
    assert frames > 0
    for topic in [
        "/camera/color/camera_info",
        "/camera/depth/image_raw",
        "/camera/labels/image_raw",
        "/camera/instances/image_raw",
        "/ground_truth/pose",
    ]:
        assert counts[topic] == frames, topic
    assert counts["/imu"] == counts["/sim/truth/state"] > 0
    assert counts["/gnss/raw"] == counts["/sim/truth/gnss"] > 0
    assert counts["/sim/scene_graph"] == counts["/sim/label_map"] == counts["/tf_static"] == 1
    # The sim's GPS ephemeris, once, as a RINEX navigation file the estimator stage reads.
    nav = [m for t, _, _, m in messages if t == "/gnss/rinex/nav"]
    assert len(nav) == 1 and "NAV DATA" in nav[0].splitlines()[0]
    if made_here:  # 2 s: IMU at 200 Hz, camera at 10 Hz, GNSS at 1 Hz, both ends included
        assert (counts["/imu"], frames, counts["/gnss/raw"]) == (401, 21, 3)

    encodings = {"/camera/color/image_raw": ("rgb8", 3), "/camera/depth/image_raw": ("16UC1", 2),
                 "/camera/labels/image_raw": ("mono8", 1), "/camera/instances/image_raw": ("mono16", 2)}
    for topic, _, _, m in messages:
        if topic in encodings:
            enc, bpp = encodings[topic]
            assert m.encoding == enc and m.step == m.width * bpp and len(m.data) == m.step * m.height

    assert set(attachments) == {"scene_hsg.json", "scene.json", "label_map.json", "camera.json",
                                "sim_config.json", "mesh.ply"}
    assert attachments["mesh.ply"][1].startswith(b"ply\n")
    hsg = json.loads(attachments["scene_hsg.json"][1])
    assert hsg["format"] == "chiro-hsg"
    latched = next(m for t, _, _, m in messages if t == "/sim/scene_graph")
    assert json.loads(latched.data) == hsg
    agents = json.loads(attachments["scene.json"][1])["agents"]
    tracked = [v for v in hsg["vertices"] if v["attributes"].get("track")]
    assert {v["attributes"]["common"]["role"] for v in tracked} >= {"person", "animal"}
    assert len(tracked) == len(agents)
    camera = json.loads(attachments["camera.json"][1])
    info = next(m for t, _, _, m in messages if t == "/camera/color/camera_info")
    assert (info.width, info.height, info.k[0], info.k[2]) == (camera["width"], camera["height"], camera["fx"], camera["cx"])


def test_noise_free_pseudoranges_match_the_logged_truth(sim_log):
    path, made_here = sim_log
    if not made_here and os.environ.get("CHIRO_SIM_MCAP_NOISE_FREE") != "1":
        pytest.skip("the given log may be noisy (set CHIRO_SIM_MCAP_NOISE_FREE=1 if it was made with --noise-free)")
    messages, _, _ = _read(path)
    raw = [m for t, _, _, m in messages if t == "/gnss/raw"]
    truth = [m for t, _, _, m in messages if t == "/sim/truth/gnss"]
    checked = 0
    for epoch, tr in zip(raw, truth):
        assert (epoch.header.stamp.sec, epoch.header.stamp.nanosec) == (tr.header.stamp.sec, tr.header.stamp.nanosec)
        for o, s in zip(epoch.observations, tr.satellites):
            assert o.sat_id == s.sat_id
            clocks = SPEED_OF_LIGHT * (tr.rx_clock_bias_s - s.sat_clock_bias_s + s.tgd_s)
            residual = o.pseudorange_m - s.geometric_range_m - clocks - s.iono_m - s.tropo_m
            assert abs(residual) < 1e-6, (o.sat_id, residual)
            d = [s.sat_position_ecef.x - tr.receiver_ecef.x, s.sat_position_ecef.y - tr.receiver_ecef.y,
                 s.sat_position_ecef.z - tr.receiver_ecef.z]
            assert abs(math.sqrt(sum(x * x for x in d)) - s.geometric_range_m) < 1e-3
            checked += 1
    assert checked >= 6 * len(raw)
