"""``blind-planner topics list|echo|hz`` against a real publisher running in another process."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry

from blind_planner import cli
from blind_planner.run.topics_cli import format_message, import_message, rate_stats

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.ros

PUBLISHER = r"""
import rclpy
from rclpy.node import Node
from geometry_msgs.msg import PoseStamped
from std_msgs.msg import String
from blind_planner.nodes.common import LATCHED_QOS, STEP_QOS

rclpy.init()
node = Node("topics_test_publisher")
pose_pub = node.create_publisher(PoseStamped, "tp/pose", STEP_QOS)
latched = node.create_publisher(String, "tp/latched", LATCHED_QOS)
latched.publish(String(data="hello 'latched'"))
k = 0

def tick():
    global k
    msg = PoseStamped()
    msg.header.frame_id = "map"
    msg.pose.position.x = float(k)
    msg.pose.orientation.w = 1.0
    pose_pub.publish(msg)
    k += 1

node.create_timer(0.05, tick)
print("ready", flush=True)
try:
    rclpy.spin(node)
except BaseException:
    pass
"""


@pytest.fixture(scope="module")
def publisher(tmp_path_factory):
    """A publisher process in this test's ROS domain (inherited environment), always stopped."""
    log = tmp_path_factory.mktemp("pub") / "publisher.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-c", PUBLISHER], cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        end = time.monotonic() + 30
        while "ready" not in log.read_text().splitlines() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.05)
        assert "ready" in log.read_text().splitlines(), log.read_text()
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def test_list_shows_type_and_counts(publisher, capsys):
    assert cli.main(["topics", "list", "--wait", "1.5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    pose = [ln for ln in lines if ln.startswith("/tp/pose ")]
    assert len(pose) == 1 and pose[0].split() == ["/tp/pose", "geometry_msgs/msg/PoseStamped", "1", "publisher,",
                                                  "0", "subscribers"]
    assert any(ln.split()[:2] == ["/tp/latched", "std_msgs/msg/String"] for ln in lines)


def test_echo_prints_n_messages(publisher, capsys):
    assert cli.main(["topics", "echo", "tp/pose", "-n", "2", "--timeout", "20"]) == 0
    out = capsys.readouterr().out
    blocks = [b for b in out.split("---\n") if b.strip()]
    assert len(blocks) == 2
    docs = [yaml.safe_load(b) for b in blocks]
    assert all(d["header"]["frame_id"] == "map" and d["pose"]["orientation"]["w"] == 1.0 for d in docs)
    assert docs[1]["pose"]["position"]["x"] == docs[0]["pose"]["position"]["x"] + 1.0


def test_echo_gets_a_latched_message(publisher, capsys):
    assert cli.main(["topics", "echo", "/tp/latched", "-n", "1", "--timeout", "20"]) == 0
    assert capsys.readouterr().out == "data: 'hello ''latched'''\n---\n"


def test_hz_measures_the_rate(publisher, capsys):
    assert cli.main(["topics", "hz", "/tp/pose", "--window", "2"]) == 0
    out = capsys.readouterr().out
    rate = float(out.split("average rate ")[1].split()[0])
    assert 12.0 < rate < 25.0, out


def test_echo_of_a_missing_topic_times_out(capsys):
    assert cli.main(["topics", "echo", "/tp/none", "-n", "1", "--timeout", "1"]) == 1
    assert "topic /tp/none did not appear within 1 s" in capsys.readouterr().err


def test_run_folder_selects_the_domain(publisher, tmp_path, capsys):
    (tmp_path / "run.json").write_text(json.dumps({"domain_id": int(os.environ["ROS_DOMAIN_ID"])}))
    assert cli.main(["topics", "list", "--run", str(tmp_path)]) == 0
    assert "/tp/pose" in capsys.readouterr().out
    assert cli.main(["topics", "list", "--run", str(tmp_path / "missing")]) == 2
    assert "cannot read the run's domain id" in capsys.readouterr().err


def test_format_message_nested_sequences_bytes_and_arrays():
    status = DiagnosticStatus(level=b"\x02", name="x", values=[KeyValue(key="a", value="1"), KeyValue(key="b")])
    assert format_message(status) == (
        "level: 2\nname: 'x'\nmessage: ''\nhardware_id: ''\nvalues:\n"
        "  - key: 'a'\n    value: '1'\n  - key: 'b'\n    value: ''")
    odom = Odometry()
    odom.pose.covariance[0] = 0.5
    doc = yaml.safe_load(format_message(odom))
    assert doc["pose"]["covariance"][:2] == [0.5, 0.0] and len(doc["pose"]["covariance"]) == 36
    assert doc["child_frame_id"] == "" and doc["twist"]["twist"]["linear"]["x"] == 0.0


def test_import_message_and_rate_stats():
    assert import_message("nav_msgs/msg/Odometry") is Odometry
    assert import_message("nav_msgs/Odometry") is Odometry
    with pytest.raises(ImportError, match="not installed"):
        import_message("nav_msgs/msg/Nope")
    stats = rate_stats([0.0, 0.1, 0.2, 0.4])
    assert stats["rate_hz"] == pytest.approx(7.5) and stats["max_s"] == pytest.approx(0.2)
    assert rate_stats([1.0]) is None
