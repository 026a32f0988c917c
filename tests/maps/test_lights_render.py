"""Light groups and the packed per-frame state; the figure renderer and ``lyftprep render``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lyftprep.cli import main as cli_main
from lyftprep.maps.lights import COLOR_CODE, LightStateEncoder, group_codes, light_groups, light_state_from_faces
from lyftprep.maps.vector import Lane, TrafficLight, TrafficLightFace, VectorMap
from lyftprep.render import RenderStyle, raster_from_world_for, render_sample
from tests.factories import make_scene


def _toy_map() -> VectorMap:
    xyz = np.array([[0.0, 0, 0], [10, 0, 0]])

    def shifted(dy: float) -> np.ndarray:
        return xyz + np.array([0.0, dy, 0.0])

    faces = [
        TrafficLightFace("r1", "signal_red_face", "RED"),
        TrafficLightFace("g1", "signal_green_face", "GREEN"),
        TrafficLightFace("y1", "signal_yellow_face", "YELLOW"),
        TrafficLightFace("g2", "signal_left_arrow_green_face", "GREEN"),
    ]
    lanes = [
        Lane("a", xyz, shifted(-3), ("L1", "r1", "g1", "y1")),
        Lane("b", xyz, shifted(3), ("L1", "g1", "r1", "y1")),  # same faces, another order: same group
        Lane("c", xyz, shifted(6), ("L2", "g2")),
        Lane("d", xyz, shifted(9), ("L1",)),  # a light id but no face: uncontrolled for colours
        Lane("e", xyz, shifted(12)),
    ]
    return VectorMap(lanes, [], [TrafficLight("L1", ("r1", "g1", "y1")), TrafficLight("L2", ("g2",))], faces)


def test_light_groups_and_packed_state():
    groups, lane_group = light_groups(_toy_map())
    assert lane_group.tolist() == [1, 1, 2, 0, 0]
    assert groups.group_faces == (("g1", "r1", "y1"), ("g2",))
    enc = LightStateEncoder(groups)
    state = enc.encode(np.array(["g1", "g2", "zz"]), np.array([True, True, True]))  # unknown face ignored
    assert state.dtype == np.int32
    assert state.tolist() == [1 * 4 + COLOR_CODE["GREEN"], 2 * 4 + COLOR_CODE["GREEN"]]
    assert group_codes(state, groups.n_groups).tolist() == [0, 2, 2]
    # an inactive face does not count; several active faces of a group: RED > YELLOW > GREEN
    assert enc.encode(np.array(["g1", "r1"]), np.array([True, False])).tolist() == [4 + 2]
    assert enc.encode(np.array(["g1", "y1"]), np.array([True, True])).tolist() == [4 + 3]
    assert enc.encode(np.array(["y1", "r1", "g1"]), np.array([True, True, True])).tolist() == [4 + 1]
    status = np.array([[1.0, 0, 0], [0, 1.0, 0]], dtype=np.float32)
    assert light_state_from_faces(groups, np.array(["r1", "g2"]), status).tolist() == [4 + 1]
    assert light_state_from_faces(groups, np.zeros(0, dtype="<U16"), np.zeros((0, 3))).tolist() == []
    with pytest.raises(ValueError, match="group 9"):
        group_codes(np.array([9 * 4 + 1]), groups.n_groups)


def test_render_without_map_draws_the_av_at_the_centre_and_a_fading_history():
    scene = make_scene(n_frames=30, n_tracks=8, seed=2, spread_m=25.0)
    style = RenderStyle()
    img = render_sample(scene, 20, None, style)
    assert img.shape == (512, 512, 3) and img.dtype == np.uint8
    # the AV's colour around the centre (the AV heads right: its box spans columns 256 ± 9.7)
    patch = img[254:259, 246:254].reshape(-1, 3).astype(int)
    assert (np.abs(patch - style.av_rgb).sum(axis=1) < 60).any()
    # history: the AV drives 0.5 m per frame; 7.2 m behind its present centre only the box of t−10 reaches
    # (its rear is 5 + 2.435 m back, t−9's 6.935 m): a faint trace of the AV's colour
    rfw = raster_from_world_for(scene, 20, style)
    yaw = scene.ego_yaw_rad[20]
    behind = scene.ego_translation_m[20, :2] - 7.2 * np.array([np.cos(yaw), np.sin(yaw)])
    c, r = (behind @ rfw[:2, :2].T + rfw[:2, 2]).round().astype(int)
    old = img[r, c].astype(int)
    present = img[256, 250].astype(int)
    assert (old != 255).any()
    assert 0 < np.abs(old - 255).sum() < 0.3 * np.abs(present - 255).sum()
    # the first frame has no history: only the present boxes
    assert (render_sample(scene, 0) != 255).any()


def test_render_cli_writes_a_png(real_sample_dir, tmp_path):
    out = tmp_path / "fig.png"
    rc = cli_main(
        [
            "render", "--store", str(real_sample_dir / "single_scene.zarr"), "--map",
            str(real_sample_dir / "maps" / "map_a.pb"), "--meta", str(real_sample_dir / "meta.json"),
            "--scene", "0", "--frame", "30", "--out", str(out), "--cache", str(tmp_path / "cache"),
        ]
    )  # fmt: skip
    assert rc == 0
    img = cv2.imread(str(out))
    assert img.shape == (512, 512, 3)
    road_bgr = np.array([31, 17, 17])
    assert (np.abs(img.astype(int) - road_bgr).sum(axis=-1) < 10).mean() > 0.05  # the map is there


def test_render_cli_errors_exit_2(real_sample_dir, tmp_path, capsys):
    store = str(real_sample_dir / "single_scene.zarr")
    assert cli_main(["render", "--store", store, "--frame", "9999", "--out", str(tmp_path / "x.png")]) == 2
    assert "frame 9999" in capsys.readouterr().err
    rc = cli_main(["render", "--store", store, "--map", "m.pb", "--out", str(tmp_path / "x.png")])
    assert rc == 2 and "--meta" in capsys.readouterr().err
    rc = cli_main(
        ["render", "--store", store, "--map", str(tmp_path / "nope.pb"), "--meta", str(real_sample_dir / "meta.json"),
         "--out", str(tmp_path / "x.png")]
    )  # fmt: skip
    assert rc == 2 and "nope.pb" in capsys.readouterr().err
