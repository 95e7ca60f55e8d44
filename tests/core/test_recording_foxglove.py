"""Session recordings as Foxglove shows them (patchmon.recording's Foxglove scene), on a real
recording: a short simulated C4 session (real MuJoCo cell, the real executor and router) whose
monitor draws the real corridor P_t (eq. 5, ``monitor.geometry``) and takes its evidence region
from the simulator's ground truth (the obstacle's image box while it is inside the corridor), so
every overlay has something to show within three seconds of session time.

Checked twice: with the Python ``mcap`` reader (always), and with Foxglove's own TypeScript reader
(``@mcap/core``, protobuf decoded with the schemas embedded in the file: ``tools/mcap_check``),
which skips only where node or the installed package is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from backend.runtime.executor import Executor
from drivers.sim.episode import EpisodeConfig, make_policies, policy_phases
from drivers.sim.sim_cell import SimCell
from monitor.geometry import CellGeometry
from patchmon.camera import Camera
from patchmon.cell import CellConfig, load_cell
from patchmon.contracts import ARMS, ArmState, Frame, InterventionSignal, PolicyContext
from patchmon.kinematics import PiperKinematics
from patchmon.overlay import ARM_COLORS, LAYER_NAMES
from patchmon.recording import RecordingReader, RecordingWriter, recover
from patchmon.recording._foxglove import (
    CELL_URDF_ATTACHMENT,
    CellScene,
    mask_outlines,
    quaternion_xyzw,
    table_points,
)
from tests.stand_in import FrameOnlyMonitor

ROOT = Path(__file__).resolve().parents[2]
CHECK = ROOT / "tools" / "mcap_check"
SECONDS = 2.7
"""The C4 obstacle (seed 1, right arm: its entry comes at 0.4 s) is in the right arm's corridor
well before the session's end."""


class CorridorTruthMonitor(FrameOnlyMonitor):
    """The corridor from the kinematics (the real eq. 5), the evidence from ground truth (a test
    stand-in: the overlays need a region, not PATCH's judgement of one)."""

    name = "corridor-truth"

    def __init__(self, cell: SimCell, policies) -> None:
        super().__init__()
        self.sim, self.policies = cell, policies
        self.geo = CellGeometry(cell.cell)

    def _step_frame(self, frame: Frame) -> dict[str, InterventionSignal]:
        truth = self.sim.truth(frame.policy, policy_phases(self.policies))
        grid = self.geo.grid
        pw, ph = grid.patch_size
        out = {}
        for arm in ARMS:
            st, ctx, a = frame.arms[arm], frame.policy[arm], truth.arms[arm]
            P = self.geo.corridor(arm, st, ctx)
            y = bool(a.event_present and a.in_corridor_tcp and a.obstacle_box is not None)
            region = box = None
            if y:
                box = tuple(float(v) for v in a.obstacle_box)
                cols = np.arange(grid.w) * pw
                rows = np.arange(grid.h) * ph
                region = ((rows + ph > box[1]) & (rows < box[3]))[:, None] & (
                    (cols + pw > box[0]) & (cols < box[2])
                )[None, :]
            out[arm] = InterventionSignal(
                arm=arm,
                y=y,
                rho=0.4 if y else 0.0,
                policy_id=ctx.policy_id,
                q=st.q,
                tau=st.tau,
                region=region,
                box=box,
                P=P,
                corridor_count=int((P > 0.5).sum()),
                threshold=0.2,
            )
        return out


@dataclass
class Session:
    path: Path
    cell: CellConfig
    n_frames: int


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    cfg = EpisodeConfig(task="both", scenario="C4", seed=1, seconds=SECONDS, target_arm="right")
    cell = SimCell(cfg)
    cell.connect()
    path = tmp_path_factory.mktemp("fox") / "c4.mcap"
    try:
        pols = make_policies(cell)
        with RecordingWriter(path, cell.cell, {"scenario": "C4"}) as rec:
            ex = Executor(
                cell,
                pols,
                CorridorTruthMonitor(cell, pols),
                recorder=rec,
                truth=lambda ctx: cell.truth(ctx, policy_phases(pols)),
                holding=cell.holding_object,
                before_frame=lambda ctx: cell.prepare_scenario(pols),
            )
            n = int(round(SECONDS * cell.cell.rate_hz))
            ex.run(n)
    finally:
        cell.disconnect()
    return Session(path, cell.cell, n)


def _decoded(path: Path) -> dict[str, list[tuple[int, int, object]]]:
    """``topic → [(seq, log_time, message)]``: protobuf decoded with the file's own schemas,
    JSON as dicts."""
    out: dict[str, list[tuple[int, int, object]]] = {}
    factory, decoders = DecoderFactory(), {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
            out.setdefault(channel.topic, []).append((message.sequence, message.log_time, decoded))
    return out


def _rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix(tf) -> np.ndarray:
    r = tf.rotation
    T = np.eye(4)
    T[:3, :3] = _rotation(r.x, r.y, r.z, r.w)
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def _world(tfs, frame: str) -> np.ndarray:
    """A frame's world pose by walking one /tf message's parent links up to ``world``."""
    by_child = {tf.child_frame_id: tf for tf in tfs}
    T = np.eye(4)
    while frame != "world":
        tf = by_child[frame]
        T = _matrix(tf) @ T
        frame = tf.parent_frame_id
    return T


# ----------------------------------------------------------------------------- pure parts


def test_quaternion_round_trips_rotations() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        back = np.array(quaternion_xyzw(_rotation(*q)))
        assert np.allclose(back, q) or np.allclose(back, -q)


def test_mask_outlines_follow_the_patch_borders() -> None:
    mask = np.zeros((4, 5), bool)
    mask[1:3, 2:4] = True  # patches (1..2, 2..3) on a 100 x 80 image: 20 x 20 px patches
    (outline,) = mask_outlines(mask, 100, 80)
    assert outline.min(axis=0) == pytest.approx([40, 20], abs=1.0)
    assert outline.max(axis=0) == pytest.approx([80, 60], abs=1.0)
    two = np.zeros((4, 5), bool)
    two[0, 0] = two[3, 4] = True
    assert len(mask_outlines(two, 100, 80)) == 2


def test_table_points_are_where_the_camera_sees_them() -> None:
    cell = load_cell()
    cam: Camera = cell.top_camera()
    world = np.array([[0.1, 0.3, 0.0], [-0.2, 0.5, 0.0], [0.4, 0.1, 0.0]])
    uv, _ = cam.project(world)
    assert np.allclose(table_points(cam, uv, 0.0), world, atol=1e-6)


def test_the_cell_urdf_names_every_frame_of_the_transforms() -> None:
    cell = load_cell()
    scene = CellScene(cell)
    root = ET.fromstring(scene.urdf())
    links = {el.get("name") for el in root.findall("link")}
    assert links == set(scene.frame_names())
    joints = root.findall("joint")
    assert {j.find("child").get("link") for j in joints} == links - {"world"}
    assert all(j.find("parent").get("link") in links for j in joints)
    assert not root.findall(".//mesh")  # primitive shapes only: nothing Foxglove must fetch
    ns = 10**18
    q = {
        arm: ArmState(q=cell.arms[arm].home_q, tau=np.zeros(7), gripper_effort=0.0) for arm in ARMS
    }
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    tfs = FrameTransforms.FromString(scene.transforms(q, ns)).transforms
    assert {tf.child_frame_id for tf in tfs} == links - {"world"}
    kin = PiperKinematics(cell.arms["left"].base, cell.arms["left"].urdf)
    assert np.allclose(_world(tfs, "left/tcp"), kin.tcp(cell.arms["left"].home_q), atol=1e-9)


def test_a_writer_without_the_scene_writes_the_format_as_before(tmp_path: Path) -> None:
    cell = load_cell()
    ctx = PolicyContext("p", np.zeros((4, 7)), 0)
    st = ArmState(q=cell.arms["left"].home_q, tau=np.zeros(7), gripper_effort=0.0)
    frame = Frame(0, 0.0, None, {}, {a: st for a in ARMS}, {a: ctx for a in ARMS})
    with RecordingWriter(tmp_path / "old.mcap", cell, foxglove=False) as w:
        w.write(frame)
    with open(tmp_path / "old.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert not list(make_reader(f).iter_attachments())
    assert topics == {"/frame", "/arm/left/joint_state", "/arm/right/joint_state"} | {
        "/policy/left",
        "/policy/right",
    }
    (got,) = list(RecordingReader(tmp_path / "old.mcap").frames(strict=True))
    assert got.extras == {}


# ----------------------------------------------------------------------------- a real session


def test_transforms_for_every_link_on_every_frame(session: Session) -> None:
    msgs = _decoded(session.path)
    frames = msgs["/frame"]
    assert len(frames) == session.n_frames
    tf = {seq: (lt, m) for seq, lt, m in msgs["/tf"]}
    scene = CellScene(session.cell)
    expected = set(scene.frame_names()) - {"world"}
    joints = {seq: m for seq, _, m in msgs["/arm/right/joint_state"]}
    kin = session.cell.arms["right"].kinematics()
    for seq, log_time, _ in frames:
        lt, m = tf[seq]
        assert lt == log_time
        assert {t.child_frame_id for t in m.transforms} == expected, seq
        assert all(t.timestamp.ToNanoseconds() == log_time for t in m.transforms)
        q = np.asarray(joints[seq]["position"], float)
        assert np.allclose(_world(m.transforms, "right/tcp"), kin.tcp(q), atol=1e-6)
    # the images sit in their frames: every image's frame_id is a /tf frame
    for topic in ("/cam/top", "/cam/wrist_left", "/cam/wrist_right"):
        assert {m.frame_id for _, _, m in msgs[topic]} <= expected
    (urdf,) = msgs["/robot_description"]
    root = ET.fromstring(urdf[2]["data"])
    assert {el.get("name") for el in root.findall("link")} == expected | {"world"}
    with open(session.path, "rb") as f:
        names = {a.name for a in make_reader(f).iter_attachments()}
    assert names == {CELL_URDF_ATTACHMENT, "urdf/left/piper.urdf", "urdf/right/piper.urdf"}
    assert {t for t in msgs if t.startswith("/calibration/")} == {
        f"/calibration/{c}" for c in session.cell.cameras
    }


def test_annotations_and_scene_on_every_frame_with_a_signal(session: Session) -> None:
    msgs = _decoded(session.path)
    top_time = {seq: m.timestamp.ToNanoseconds() for seq, _, m in msgs["/cam/top"]}
    signals = {
        arm: {seq: m for seq, _, m in msgs[f"/monitor/{arm}"]} for arm in ARMS
    }  # the recorded signals (JSON)
    with_signal = set(signals["left"])
    assert with_signal and len(with_signal) < session.n_frames  # the monitor runs every 2nd tick
    corridor = {seq: m for seq, _, m in msgs["/top/corridor"]}
    evidence = {seq: m for seq, _, m in msgs["/top/evidence_region"]}
    assert set(corridor) == set(evidence) == with_signal
    top = session.cell.top_camera()
    boxes = 0
    for seq in with_signal:
        assert corridor[seq].timestamp.ToNanoseconds() == top_time[seq]
        assert evidence[seq].timestamp.ToNanoseconds() == top_time[seq]
        for arm in ARMS:
            s = signals[arm][seq]
            color = ARM_COLORS[arm]
            polys = [p for p in corridor[seq].points if p.metadata[0].value == arm]
            assert bool(polys) == (s["corridor_count"] > 0), (seq, arm)
            for p in polys:
                assert p.type == p.Type.LINE_LOOP and len(p.points) >= 4
                assert round(p.outline_color.r * 255) == color[0]
                assert 0 < p.fill_color.a < 1
            marks = [p for p in evidence[seq].points if p.metadata[0].value == arm]
            box_marks = [p for p in marks if p.metadata[1].value == "box"]
            if s["box"] is None:
                assert not marks
                continue
            boxes += arm == "right"
            (b,) = box_marks
            x0, y0, x1, y1 = s["box"]
            got = np.array([(p.x, p.y) for p in b.points])
            assert np.allclose(got, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
            assert len(marks) > 1  # the region's outline too
            assert any(LAYER_NAMES["K"] in t.text for t in evidence[seq].texts)
    assert boxes >= 1, "the C4 obstacle never entered the right arm's corridor"

    for arm in ARMS:
        scene = {seq: m for seq, _, m in msgs[f"/scene/{arm}"]}
        assert set(scene) == {seq for seq, _, _ in msgs["/frame"]}
        for seq, m in scene.items():
            ents = {e.id: e for e in m.entities}
            path = ents["chunk path"].lines[0]
            assert path.type == path.Type.LINE_STRIP and len(path.points) >= 2
            assert ents["chunk path"].frame_id == "world"
            if seq not in with_signal:
                assert "evidence region" not in ents and not m.deletions
                continue
            box = signals[arm][seq]["box"]
            if box is None:
                assert [d.id for d in m.deletions] == ["evidence region"]
                continue
            loop = ents["evidence region"].lines[0]
            pts = np.array([[p.x, p.y, p.z] for p in loop.points])
            uv, _ = top.project(pts)
            x0, y0, x1, y1 = box
            assert uv == pytest.approx(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), abs=1e-3)
            assert np.allclose(pts[:, 2], session.cell.workspace.z, atol=0.01)


def test_the_reader_and_recovery_pass_the_scene_by(session: Session, tmp_path: Path) -> None:
    reader = RecordingReader(session.path)
    frames = list(reader.frames(strict=True, images=False))
    assert len(frames) == session.n_frames == reader.n_frames
    extras = {k for f in frames for k in f.extras}
    assert extras == {f"/{kind}/{arm}" for kind in ("monitor", "router") for arm in ARMS}
    # a session killed mid-way: recovery keeps the scene of every frame it keeps, wherever the
    # cut falls (between a frame's own messages and its scene's too)
    data = session.path.read_bytes()
    for k, frac in enumerate((0.31, 0.45, 0.6, 0.6003, 0.74, 0.9)):
        cut = tmp_path / f"cut{k}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        report = recover(cut)
        assert report.recovered and 0 < report.frames < session.n_frames
        msgs = _decoded(cut)
        kept = {seq for seq, _, _ in msgs["/frame"]}
        assert len(kept) == report.frames
        assert {seq for seq, _, _ in msgs["/tf"]} == kept, frac
        for seq, _, header in msgs["/frame"]:  # each kept frame: all of its scene is there
            for topic in header["scene"]:
                assert seq in {s for s, _, _ in msgs[topic]}, (frac, seq, topic)
        assert len(msgs["/robot_description"]) == 1


# ----------------------------------------------------------------------------- Foxglove's reader


def test_foxglove_typescript_reader_decodes_the_scene(session: Session) -> None:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the @mcap/core check needs node ≥ 18")
    if not (CHECK / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("tools/mcap_check is not installed: run `make mcap-check-setup` (npm ci)")
    out = subprocess.run(
        [node, str(CHECK / "check.mjs"), str(session.path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    n = session.n_frames
    links = set(CellScene(session.cell).frame_names()) - {"world"}
    with open(session.path, "rb") as f:
        stats = make_reader(f).get_summary()
    counts = {
        stats.channels[cid].topic: c for cid, c in stats.statistics.channel_message_counts.items()
    }
    for topic in ("/tf", "/top/corridor", "/top/evidence_region", "/scene/left", "/scene/right"):
        assert summary["topics"][topic]["count"] == counts[topic], topic
        assert summary["topics"][topic]["decoded"] == counts[topic], topic
    assert summary["reader"] == "McapIndexedReader"
    assert set(summary["compression"]) <= {"zstd", "lz4", "none"}  # what the writer uses
    assert summary["frames"] == n
    assert summary["frames_with_every_link"] == n
    assert set(summary["tf_children"]) == links
    signal_frames = counts["/monitor/left"]
    assert summary["frames_with_annotations"] == signal_frames
    assert summary["annotations_off_the_top_image_time"] == 0
    assert summary["frames_with_chunk_path"] == {"left": n, "right": n}
    assert summary["frames_with_evidence_box"]["right"] >= 1
    assert summary["robot_description_links"] == len(links) + 1
    # the overlays' one name, as the channels' title
    assert summary["topics"]["/top/corridor"]["title"] == LAYER_NAMES["P"]
    assert summary["topics"]["/top/evidence_region"]["title"] == LAYER_NAMES["K"]


def test_the_layout_file_shows_what_a_session_has(session: Session) -> None:
    layout = json.loads((ROOT / "docs" / "foxglove" / "patchmon-layout.json").read_text())
    msgs = _decoded(session.path)
    named: set[str] = set()
    fields: list[tuple[str, str]] = []
    for panel, cfg in layout["configById"].items():
        image = cfg.get("imageMode", {})
        named |= {image[k] for k in ("imageTopic", "calibrationTopic") if k in image}
        named |= {a["topic"] for a in image.get("annotations", [])}
        named |= set(cfg.get("topics", {}))
        for path in cfg.get("paths", []):
            topic, field = path["value"].split(".", 1)
            fields.append((topic, field))
            named.add(topic)
        if panel.startswith("3D!"):
            assert cfg["followTf"] in CellScene(session.cell).frame_names()
    assert named <= set(msgs), sorted(named - set(msgs))
    assert {"/robot_description", "/scene/left", "/scene/right", "/top/corridor"} <= named
    for topic, field in fields:
        assert all(field in m for _, _, m in msgs[topic]), (topic, field)

    def leaves(node) -> set[str]:
        if isinstance(node, str):
            return {node}
        return leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == set(layout["configById"])
