"""The filmed demo's agreement measures on a rendered session, where the truth is known, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    from torchtrack.synth.generate import synthesize

    return synthesize("walk", tmp_path_factory.mktemp("real") / "walk", frames=3, size=(320, 240), rig="ring4",
                      shape_error_mm=0.0, progress=False)


def test_agreement_of_the_true_pose_and_of_a_shifted_one(walk, tmp_path):
    """The rendered subject at its true joints agrees with its silhouettes (IoU near 1, outline within a
    pixel, no false positive); 30 cm aside it does not, and the observed silhouette is then false positive."""
    from torchtrack.demo_real import silhouette_agreement
    from torchtrack.io.results import read_joints_csv, write_joints_csv

    urdf = next((walk / "model").glob("*.urdf"))
    truth = silhouette_agreement(walk, walk / "ground_truth", urdf)
    assert truth.iou.min() > 0.9 and truth.outline_px.max() < 1.0 and truth.false_positive.max() < 0.01
    joints = read_joints_csv(walk / "ground_truth" / "joints.csv")
    q = np.array(joints.q)
    q[:, joints.names.index("pelvis_tx")] += 0.3
    shifted = tmp_path / "shifted"
    shifted.mkdir()
    write_joints_csv(shifted / "joints.csv", joints.names, joints.frames, joints.times, q)
    off = silhouette_agreement(walk, shifted, urdf)
    assert off.iou.max() < 0.8 and off.outline_px.min() > 2.0 and off.false_positive.max() > 0.05
    s = truth.summary()
    assert set(s) == set(truth.cameras) and s[truth.cameras[0]]["iou_worst_frame"] in (0, 1, 2)


def test_real_demo_refuses_a_folder_of_another_layout(tmp_path, capsys):
    from torchtrack.cli import main

    (tmp_path / "footage").mkdir()
    assert main(["demo", "--real", str(tmp_path / "footage"), "--workdir", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert "balancing" in err and "Demo_SinglePerson" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "w").exists()
