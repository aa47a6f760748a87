"""Calibrations of other tools: Qualisys .qca.txt against hand-computed projections, the TOML formats
passed through, and the command's refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack.camera import load_calibration
from torchtrack.camera.importers import import_calibration, read_qualisys
from torchtrack.cli import main
from torchtrack.errors import CalibrationError

DEMO = Path(__file__).parent / "data" / "pose2sim-demo" / "Calib.qca.txt"

# A camera at (0, -3, 1) m looking along +y with its y axis up (world z): in Qualisys's convention its
# z axis points backwards, (0, -1, 0); its x axis is y x z = (1, 0, 0). The entries rA1 rA2 rA3 are
# column A of the camera-to-world rotation.
_CAMERA = """
    <camera active="1" avg-residual="0.3" model="none" serial="{serial}">
      <fov_video bottom="{bottom}" left="{left}" right="{right}" top="{top}"/>
      <transform r11="1" r12="0" r13="0" r21="0" r22="0" r23="1" r31="0" r32="-1" r33="0"
                 x="{x}" y="-3000" z="1000"/>
      <intrinsic centerPointU="{cu}" centerPointV="61440" focalLengthU="102400" focalLengthV="102400"
                 radialDistortion1="{k1}" radialDistortion2="{k2}" radialDistortion3="0"
                 tangentalDistortion1="{p1}" tangentalDistortion2="{p2}" skew="0"/>
    </camera>"""


def _qca(tmp_path: Path, cameras: list[dict], name: str = "c.qca.txt") -> Path:
    base = dict(bottom=1919, left=0, right=1079, top=0, x=0, cu=34560, k1=0, k2=0, p1=0, p2=0, serial="cam1")
    body = "".join(_CAMERA.format(**{**base, **c}) for c in cameras)
    path = tmp_path / name
    path.write_text(f"<?xml version='1.0' encoding='ASCII'?>\n<calibration><cameras>{body}\n</cameras></calibration>\n")
    return path


def test_qualisys_projects_as_computed_by_hand(tmp_path):
    """f = 102400 / 64 = 1600 px, c = (540, 960). The point (0.5, 0, 1.2) is (0.5, 3, 0.2) from the
    camera: 3 m ahead, 0.5 m right, 0.2 m up, so u = 540 + 1600 * 0.5 / 3, v = 960 - 1600 * 0.2 / 3."""
    rig = read_qualisys(_qca(tmp_path, [{}]))
    assert rig.names == ("cam1",) and rig.sizes.tolist() == [[1080, 1920]]
    X = torch.tensor([[0.5, 0.0, 1.2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uv = rig.project(X)[0]
    np.testing.assert_allclose(uv.numpy(), [[540 + 1600 * 0.5 / 3, 960 - 1600 * 0.2 / 3], [540, 960]], atol=1e-9)
    np.testing.assert_allclose((rig.R[0] @ X[0] + rig.t[0]).numpy(), [0.5, -0.2, 3.0], atol=1e-12)


def test_qualisys_window_binning_and_distortion(tmp_path):
    """The video window moves the principal point by its corner and sets the size; binning divides
    both; distortions are read in 1/64 as Pose2Sim reads them, in OpenCV's order k1 k2 p1 p2 k3."""
    window = read_qualisys(_qca(tmp_path, [{"left": 100, "top": 40, "right": 1179, "bottom": 1959, "k1": -3.2,
                                             "k2": 0.128, "p1": 0.0064, "p2": -0.0032}]))
    assert window.sizes.tolist() == [[1080, 1920]]
    np.testing.assert_allclose(window.K[0, :2, 2].numpy(), [440.0, 920.0])
    np.testing.assert_allclose(window.dist[0].numpy(), [-0.05, 0.002, 0.0001, -0.00005, 0.0])
    binned = read_qualisys(_qca(tmp_path, [{}]), binning=2)
    assert binned.sizes.tolist() == [[540, 960]]
    np.testing.assert_allclose(binned.K[0].numpy(), [[800, 0, 270], [0, 800, 480], [0, 0, 1]])
    metres = read_qualisys(_qca(tmp_path, [{"x": 0}]), units="m")  # positions read as metres: 1000x farther
    np.testing.assert_allclose(metres.t[0].numpy(), [0.0, 1000.0, 3000.0], atol=1e-9)


def test_qualisys_cameras_in_natural_order(tmp_path):
    rig = read_qualisys(_qca(tmp_path, [{"serial": "cam10", "x": 10}, {"serial": "cam2", "x": 20},
                                        {"serial": "cam1", "x": 30}]))
    assert rig.names == ("cam1", "cam2", "cam10")
    centres = -(rig.R.transpose(1, 2) @ rig.t[..., None])[..., 0]
    np.testing.assert_allclose(centres[:, 0].numpy(), [0.03, 0.02, 0.01], atol=1e-12)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('focalLengthU="102400" ', ""), "camera 'cam1': missing attribute 'focalLengthU'"),
        (lambda t: t.replace('r22="0"', 'r22="1"'), "is not a rotation"),
        (lambda t: t.replace('x="0"', 'x="nan"'), "attribute 'x' is not finite"),
        (lambda t: t.replace('x="0"', 'x="left"'), "attribute 'x' is not a number"),
        (lambda t: t.replace("</calibration>", ""), "not a Qualisys XML calibration"),
        (lambda t: t.replace("<cameras>", "<kameras>").replace("</cameras>", "</kameras>"), "no <cameras><camera>"),
    ],
)
def test_qualisys_bad_files_name_the_fault(tmp_path, edit, message):
    path = _qca(tmp_path, [{}])
    path.write_text(edit(path.read_text()))
    with pytest.raises(CalibrationError, match="c.qca.txt") as err:
        read_qualisys(path)
    assert message in str(err.value)


def test_pose2sim_demo_calibration_sees_the_force_plate():
    """The demo's four cameras (2.5-4 m away) see the world origin, on the force plate, in front of them
    and inside their 1088 x 1920 images, below the centre (the floor), and a point 1 m above it higher."""
    rig = read_qualisys(DEMO)
    assert rig.names == ("cam01", "cam02", "cam03", "cam04")
    assert rig.sizes.tolist() == [[1088, 1920]] * 4
    assert float(rig.K[0, 0, 0]) == pytest.approx(107599.671875 / 64)
    X = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    depth = (torch.einsum("cij,nj->cni", rig.R, X) + rig.t[:, None])[..., 2]
    assert bool(((depth > 2.0) & (depth < 5.0)).all())
    uv = rig.project(X)
    assert bool(((uv[:, 0, 0] > 0) & (uv[:, 0, 0] < 1088) & (uv[:, 0, 1] > 960) & (uv[:, 0, 1] < 1920)).all())
    assert bool((uv[:, 1, 1] < uv[:, 0, 1]).all())


def test_toml_formats_pass_through_checked(tmp_path):
    out = tmp_path / "calibration.toml"
    assert main(["calibration", "import", str(DEMO), "--from", "qualisys", "--out", str(out)]) == 0
    rig = load_calibration(out)
    again = tmp_path / "again.toml"
    assert main(["calibration", "import", str(out), "--from", "pose2sim", "--out", str(again)]) == 0
    same = load_calibration(again)
    for a, b in ((rig.K, same.K), (rig.rvec, same.rvec), (rig.t, same.t), (rig.dist, same.dist)):
        assert torch.equal(a, b)
    in_mm = import_calibration(out, "anipose", units="mm")
    np.testing.assert_allclose(in_mm.t.numpy(), rig.t.numpy() * 1e-3)


def test_command_refuses_without_losing_anything(tmp_path, capsys):
    out = tmp_path / "calibration.toml"
    out.write_text("keep me\n")
    assert main(["calibration", "import", str(DEMO), "--from", "qualisys", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and out.read_text() == "keep me\n"
    bad = tmp_path / "bad.qca.txt"
    bad.write_text("<calibration/>")
    assert main(["calibration", "import", str(bad), "--from", "qualisys", "--out", str(tmp_path / "x.toml")]) == 2
    assert "bad.qca.txt" in capsys.readouterr().err and not (tmp_path / "x.toml").exists()
    assert main(["calibration", "import", str(DEMO), "--from", "pose2sim", "--out", str(tmp_path / "y.toml")]) == 2
    assert "Calib.qca.txt" in capsys.readouterr().err and not (tmp_path / "y.toml").exists()
    assert main(["calibration", "import", str(DEMO), "--from", "qualisys", "--out", str(out), "--overwrite"]) == 0
    assert load_calibration(out).names == ("cam01", "cam02", "cam03", "cam04")


# The camera of the hand computation above in OpenCV's convention: x_cam = R x_world + t with R's rows
# the camera's x (1, 0, 0), y (0, 0, -1) (down) and z (0, 1, 0) (ahead) axes, t = -R (0, -3, 1).
_R_CV = "1, 0, 0, 0, 0, -1, 0, 1, 0"
_YAML = """%YAML:1.0
---
image_width: 1080
image_height: 1920
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1600., 0., 540., 0., 1600., 960., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {R} ]
tvec: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ {t} ]
"""
_XML = """<?xml version="1.0"?>
<opencv_storage>
<image_width>1080</image_width>
<image_height>1920</image_height>
<camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>
  <data>1600. 0. 540. 0. 1600. 960. 0. 0. 1.</data></camera_matrix>
<distortion_coefficients type_id="opencv-matrix"><rows>5</rows><cols>1</cols><dt>d</dt>
  <data>0. 0. 0. 0. 0.</data></distortion_coefficients>
<R type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt><data>{R}</data></R>
<tvec type_id="opencv-matrix"><rows>3</rows><cols>1</cols><dt>d</dt><data>{t}</data></tvec>
</opencv_storage>
"""


@pytest.mark.parametrize(("kind", "template"), [("yml", _YAML), ("xml", _XML)])
def test_opencv_files_project_as_computed_by_hand(tmp_path, kind, template):
    sep = ", " if kind == "yml" else " "
    path = tmp_path / f"front.{kind}"
    path.write_text(template.format(R=_R_CV.replace(", ", sep), t=sep.join(["0", "1", "3"])))
    rig = import_calibration(path, "opencv")
    assert rig.names == ("front",) and rig.sizes.tolist() == [[1080, 1920]]
    uv = rig.project(torch.tensor([[0.5, 0.0, 1.2]], dtype=torch.float64))[0, 0]
    np.testing.assert_allclose(uv.numpy(), [540 + 1600 * 0.5 / 3, 960 - 1600 * 0.2 / 3], atol=1e-9)
    mm = tmp_path / f"mm.{kind}"
    mm.write_text(template.format(R=_R_CV.replace(", ", sep), t=sep.join(["0", "1000", "3000"])))
    with pytest.raises(CalibrationError, match="--units mm"):
        import_calibration(mm, "opencv")
    assert torch.allclose(import_calibration(mm, "opencv", units="mm").t, rig.t)


def test_opencv_intrinsics_and_extrinsics_of_several_cameras(tmp_path):
    """EasyMocap's pair of files: names, K_/dist_ and sizes in one, R_ (Rodrigues) or Rot_ and T_ in the other."""
    intri = tmp_path / "intri.yml"
    intri.write_text("""%YAML:1.0
---
names:
  - "a"
  - "b"
K_a: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [1600., 0., 540., 0., 1600., 960., 0., 0., 1.]
dist_a: !!opencv-matrix
  rows: 5
  cols: 1
  dt: d
  data: [-0.1, 0.01, 0., 0., 0.]
W_a: 1080
H_a: 1920
K_b: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [800., 0., 320., 0., 800., 240., 0., 0., 1.]
size_b: [640, 480]
""")
    extri = tmp_path / "extri.yml"
    extri.write_text(f"""%YAML:1.0
---
Rot_a: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [{_R_CV}]
T_a: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [0., 1., 3.]
R_b: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [0., 0., 0.]
T_b: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [0., 0., 2.]
""")
    out = tmp_path / "calibration.toml"
    assert main(["calibration", "import", str(intri), str(extri), "--from", "opencv", "--out", str(out)]) == 0
    rig = load_calibration(out)
    assert rig.names == ("a", "b") and rig.sizes.tolist() == [[1080, 1920], [640, 480]]
    np.testing.assert_allclose(rig.dist[0].numpy(), [-0.1, 0.01, 0, 0, 0])
    uv = rig.project(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))[:, 0]  # a's centre; 2 m before b
    np.testing.assert_allclose(uv.numpy(), [[540, 960], [320, 240]], atol=1e-9)
    intri.write_text(intri.read_text().replace("size_b: [640, 480]\n", ""))
    with pytest.raises(CalibrationError, match="camera 'b': no image size"):
        import_calibration(intri, "opencv", more=[extri])
    with pytest.raises(CalibrationError, match="extri.yml.*one pose2sim file"):
        import_calibration(out, "pose2sim", more=[extri])
