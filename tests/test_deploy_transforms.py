"""Frames and calibration: round trips, the rigid fit, calibration files and `calibrate`."""

import json

import numpy as np
import pytest

from legion.cli import main
from legion.deploy.calibration import (
    Calibration,
    load_calibration,
    load_point_pairs,
    write_point_pairs,
)
from legion.deploy.interface import Detection, RobotObservation, RobotState
from legion.deploy.mapping import GripperSpec, Real2Sim, Sim2Real
from legion.deploy.transforms import (
    RigidTransform,
    check_rotation,
    fit_rigid,
    matrix_to_quat,
    quat_to_matrix,
    random_rotation,
    rotation_angle,
    rpy_to_matrix,
)
from legion.errors import LegionError


def random_transform(rng, scale=1.0):
    return RigidTransform(random_rotation(rng), rng.normal(0, scale, 3))


def random_calibration(rng):
    return Calibration(
        base_from_world=random_transform(rng),
        base_from_camera=random_transform(rng),
        ee_from_hand=random_transform(rng, 0.05),
        camera_offset=random_transform(rng, 0.01),
        tag_from_object={"obj1": random_transform(rng, 0.03)},
    )


# --------------------------------------------------------------------------- pure math


def test_quaternion_matrix_round_trip_and_canonical_sign():
    rng = np.random.default_rng(0)
    for _ in range(200):
        r = random_rotation(rng)
        q = matrix_to_quat(r)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(quat_to_matrix(q), r, atol=1e-12)
        assert np.allclose(quat_to_matrix(-q), r, atol=1e-12)


def test_compose_and_inverse_are_exact():
    rng = np.random.default_rng(1)
    for _ in range(100):
        a, b = random_transform(rng), random_transform(rng)
        p = rng.normal(size=(20, 3))
        assert np.allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-12)
        assert (a @ a.inverse()).allclose(RigidTransform.identity(), atol=1e-12)
        assert np.allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)


def test_rpy_is_rz_ry_rx():
    r = rpy_to_matrix(0.0, 0.0, np.pi / 2)
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(rpy_to_matrix(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1])


@pytest.mark.parametrize(
    "matrix, message",
    [
        (np.diag([1.0, 1.0, -1.0]), "determinant"),
        (np.eye(3) * 1.01, "not orthonormal"),
        (np.array([[1, 0.01, 0], [0, 1, 0], [0, 0, 1.0]]), "not orthonormal"),
        (np.zeros((3, 3)), "determinant"),
    ],
)
def test_check_rotation_rejects_non_rotations(matrix, message):
    with pytest.raises(LegionError, match=message):
        check_rotation(matrix)


def test_check_rotation_reorthonormalises_within_tolerance():
    r = rpy_to_matrix(0.1, 0.2, 0.3) + 1e-8
    out = check_rotation(r)
    assert np.abs(out.T @ out - np.eye(3)).max() < 1e-14 and np.linalg.det(out) > 0


# --------------------------------------------------------------------------- round trips


def test_sim_to_real_to_sim_round_trips_are_identity():
    """Positions, orientations and displacements through every frame of a random calibration
    come back exactly (1e-9)."""
    rng = np.random.default_rng(2)
    for _ in range(50):
        cal = random_calibration(rng)
        world_from_base = cal.world_from_base
        p_world = rng.normal(size=(10, 3))
        assert np.allclose(
            world_from_base.apply(cal.base_from_world.apply(p_world)), p_world, atol=1e-9, rtol=0
        )
        # Camera measurements → world → camera.
        world_from_camera = world_from_base @ cal.base_from_camera_corrected
        p_cam = world_from_camera.inverse().apply(p_world)
        assert np.allclose(world_from_camera.apply(p_cam), p_world, atol=1e-9, rtol=0)
        # Actions → base-frame displacement → actions.
        s2r = Sim2Real(cal, period=0.05)
        a = rng.uniform(-1, 1, 3)
        back = s2r.action_from_displacement(s2r.displacement(np.append(a, 0.0)))
        assert np.allclose(back, a, atol=1e-9, rtol=0)
        # Orientation of an object: world → camera → world.
        r_world = random_rotation(rng)
        r_cam = world_from_camera.inverse().rotation @ r_world
        assert rotation_angle(world_from_camera.rotation @ r_cam, r_world) < 1e-7


def test_real2sim_rebuilds_the_sim_observation_exactly():
    """A simulated robot state and detections made from a known 39-d observation through a
    random calibration are mapped back by Real2Sim to that observation (to 1e-9)."""
    rng = np.random.default_rng(3)
    grip = GripperSpec()
    for _ in range(20):
        cal = random_calibration(rng).replace(tag_from_object={})
        world_from_base = cal.world_from_base
        camera_from_world = (world_from_base @ cal.base_from_camera_corrected).inverse()
        full = np.zeros(39)
        full[0:3] = rng.normal(size=3)
        full[3] = rng.uniform(0.3, 1.0)
        for base in (4, 11):
            full[base : base + 3] = rng.normal(size=3)
            full[base + 3 : base + 7] = matrix_to_quat(random_rotation(rng))
        full[36:39] = rng.normal(size=3)
        # The robot side: TCP pose from the hand pose, detections in the camera frame.
        r_hand_world = random_rotation(rng)
        eh = cal.ee_from_hand
        r_ee = cal.base_from_world.rotation @ r_hand_world @ eh.rotation.T
        p_ee = cal.base_from_world.apply(full[0:3]) - r_ee @ eh.translation
        state = RobotState(p_ee, matrix_to_quat(r_ee), grip.opening_from_sim(full[3]), 1.0)
        dets = []
        for label, base in (("obj1", 4), ("obj2", 11)):
            p = camera_from_world.apply(full[base : base + 3])
            r = camera_from_world.rotation @ quat_to_matrix(full[base + 3 : base + 7])
            dets.append(Detection(label, p, matrix_to_quat(r), 1.0))
        dets.append(Detection("goal", camera_from_world.apply(full[36:39]), stamp=1.0))
        r2s = Real2Sim(cal, gripper=grip)
        out = r2s.full39(RobotObservation(state, tuple(dets), 1.0))
        assert np.allclose(out[0:4], full[0:4], atol=1e-9, rtol=0)
        assert np.allclose(out[36:39], full[36:39], atol=1e-9, rtol=0)
        for base in (4, 11):
            assert np.allclose(out[base : base + 3], full[base : base + 3], atol=1e-9, rtol=0)
            q_out, q_in = out[base + 3 : base + 7], full[base + 3 : base + 7]
            assert min(np.abs(q_out - q_in).max(), np.abs(q_out + q_in).max()) < 1e-9
        assert np.allclose(out[18:36], out[0:18])  # first frame: previous = current
        paper12 = r2s.observation(RobotObservation(state, tuple(dets), 1.0), "paper12")
        assert paper12.shape == (12,) and paper12.dtype == np.float32


def test_gripper_mapping_round_trips():
    g = GripperSpec()
    for effort in np.linspace(-1, 1, 11):
        assert abs(g.effort_from_opening(g.opening_from_effort(effort)) - effort) < 1e-12
    for sim in np.linspace(g.sim_closed, 1.0, 11):
        assert abs(g.sim_from_opening(g.opening_from_sim(sim)) - sim) < 1e-12


# --------------------------------------------------------------------------- rigid fit


@pytest.mark.parametrize("seed", range(5))
def test_rigid_fit_recovers_a_random_transform_from_noisy_points(seed):
    rng = np.random.default_rng(seed)
    truth = random_transform(rng)
    pts_b = rng.uniform(-0.4, 0.4, (30, 3))
    noise = 0.001
    pts_a = truth.apply(pts_b) + rng.normal(0, noise, pts_b.shape)
    fit = fit_rigid(pts_b, pts_a)
    assert np.degrees(rotation_angle(fit.transform.rotation, truth.rotation)) < 0.5
    assert np.linalg.norm(fit.transform.translation - truth.translation) < 0.003
    assert fit.rms < 3 * noise
    assert np.linalg.det(fit.transform.rotation) > 0


def test_rigid_fit_is_exact_without_noise_and_handles_the_reflection_case():
    rng = np.random.default_rng(9)
    truth = random_transform(rng)
    # Nearly planar points: the unconstrained least-squares solution tends to a reflection.
    pts_b = np.c_[rng.uniform(-1, 1, (8, 2)), rng.normal(0, 1e-4, 8)]
    fit = fit_rigid(pts_b, truth.apply(pts_b))
    assert fit.transform.allclose(truth, atol=1e-8)
    assert np.linalg.det(fit.transform.rotation) == pytest.approx(1.0)


def test_rigid_fit_rejects_too_few_or_collinear_points():
    with pytest.raises(LegionError, match="at least 3"):
        fit_rigid(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(LegionError, match="one line"):
        fit_rigid(line, line)


# --------------------------------------------------------------------------- files


def write_yaml(path, text):
    path.write_text(text)
    return path


GOOD = """
version: 1
frames:
  base_from_world:
    translation: [0.1, 0.2, 0.3]
    rotation: {rpy_deg: [0, 0, 90]}
  base_from_camera:
    translation: [1, 0, 1]
    rotation: {quaternion_wxyz: [1, 0, 0, 0]}
  ee_from_hand:
    translation: [0, 0, 0.02]
objects:
  obj1: {translation: [0, 0, -0.01]}
"""


def test_calibration_file_round_trip_yaml_and_json(tmp_path):
    cal = load_calibration(write_yaml(tmp_path / "c.yaml", GOOD))
    assert np.allclose(cal.base_from_world.apply([1, 0, 0]), [0.1, 1.2, 0.3])
    assert np.allclose(cal.ee_from_hand.translation, [0, 0, 0.02])
    assert "obj1" in cal.tag_from_object
    for name in ("again.yaml", "again.json"):
        back = load_calibration(cal.save(tmp_path / name))
        assert back.base_from_world.allclose(cal.base_from_world, atol=1e-12)
        assert back.base_from_camera.allclose(cal.base_from_camera, atol=1e-12)
        assert back.tag_from_object["obj1"].allclose(cal.tag_from_object["obj1"], atol=1e-12)


@pytest.mark.parametrize(
    "frames, field, message",
    [
        (
            "base_from_camera: {rotation: {matrix: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}",
            "frames.base_from_camera.rotation.matrix",
            "determinant",
        ),
        (
            "base_from_camera: {rotation: {matrix: [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]}}",
            "frames.base_from_camera.rotation.matrix",
            "not orthonormal",
        ),
        (
            "base_from_camera: {rotation: {quaternion_wxyz: [1, 0, 0, 0.1]}}",
            "frames.base_from_camera.rotation.quaternion_wxyz",
            "norm",
        ),
        (
            "base_from_camera: {translation: [1, 2]}",
            "frames.base_from_camera.translation",
            "shape",
        ),
        (
            "base_from_camera: {rotation: {euler: [0, 0, 0]}}",
            "frames.base_from_camera.rotation",
            "unknown rotation form",
        ),
    ],
)
def test_bad_calibration_files_name_the_file_and_field(tmp_path, frames, field, message):
    text = f"version: 1\nframes:\n  base_from_world: {{}}\n  {frames}\n"
    path = write_yaml(tmp_path / "bad.yaml", text)
    with pytest.raises(LegionError, match=message) as err:
        load_calibration(path)
    assert str(path) in str(err.value) and f"'{field}'" in str(err.value)


def test_calibration_file_structure_errors(tmp_path):
    with pytest.raises(LegionError, match="lacks required frame"):
        load_calibration(write_yaml(tmp_path / "a.yaml", "frames: {base_from_world: {}}\n"))
    with pytest.raises(LegionError, match="unknown frame"):
        load_calibration(
            write_yaml(
                tmp_path / "b.yaml",
                "frames: {base_from_world: {}, base_from_camera: {}, tool: {}}\n",
            )
        )
    with pytest.raises(LegionError, match="version"):
        load_calibration(write_yaml(tmp_path / "c.yaml", "version: 7\nframes: {}\n"))
    with pytest.raises(LegionError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


# --------------------------------------------------------------------------- calibrate CLI


def test_calibrate_cli_recovers_the_camera_from_noisy_pairs(tmp_path, capsys):
    rng = np.random.default_rng(4)
    truth = random_transform(rng)
    cam = rng.uniform(-0.5, 0.5, (25, 3))
    base = truth.apply(cam) + rng.normal(0, 0.001, cam.shape)
    pairs = write_point_pairs(tmp_path / "pairs.csv", "base", base, "camera", cam)
    a, b = load_point_pairs(pairs, "base", "camera")
    assert np.allclose(a, base, atol=1e-6) and np.allclose(b, cam, atol=1e-6)
    existing = load_calibration(write_yaml(tmp_path / "calib.yaml", GOOD))
    out = tmp_path / "calib.yaml"
    assert main(["deploy", "calibrate", "--pairs", str(pairs), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "RMS residual" in text and "wrote" in text
    cal = load_calibration(out)
    assert np.degrees(rotation_angle(cal.base_from_camera.rotation, truth.rotation)) < 0.5
    assert np.linalg.norm(cal.base_from_camera.translation - truth.translation) < 0.003
    # The other frames of the file it updated are kept; the fit is recorded.
    assert cal.base_from_world.allclose(existing.base_from_world)
    assert cal.meta["fit"]["base_from_camera"]["pairs"] == 25


def test_calibrate_cli_errors(tmp_path, capsys):
    bad = tmp_path / "pairs.json"
    bad.write_text(json.dumps({"pairs": [{"base": [0, 0, 0], "camera": [0, 0, 0]}]}))
    assert (
        main(["deploy", "calibrate", "--pairs", str(bad), "--out", str(tmp_path / "c.yaml")]) == 2
    )
    assert "at least 3" in capsys.readouterr().err
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1, 1, (10, 3))
    shuffled = write_point_pairs(tmp_path / "p.csv", "base", pts, "camera", pts[::-1])
    code = main(
        ["deploy", "calibrate", "--pairs", str(shuffled), "--out", str(tmp_path / "c.yaml")]
    )
    assert code == 2 and "exceeds --max-rms" in capsys.readouterr().err
    hdr = tmp_path / "h.csv"
    hdr.write_text("x,y,z\n1,2,3\n")
    assert (
        main(["deploy", "calibrate", "--pairs", str(hdr), "--out", str(tmp_path / "c.yaml")]) == 2
    )
    assert "header lacks" in capsys.readouterr().err
