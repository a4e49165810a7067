"""import-bag: bag frames into a data directory, all or nothing; the whole loop on the
demo bag."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import cv2
import numpy as np
import pytest
import yaml
from import_data import directory_contents, fail, pattern, photo, rows

from affordance_ros import cli
from affordance_ros.core.encodings import (
    _COLOUR_LAYOUT,
    ImageFields,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_fields,
    scalar_to_fields,
)
from affordance_ros.core.geometry import patch_labels
from affordance_ros.core.images import read_rgb
from affordance_ros.learn import dataimport
from affordance_ros.learn.datadir import DataDir
from affordance_ros.learn.import_images import import_images
from affordance_ros.rosbag import storage as bag_storage
from affordance_ros.rosbag.import_bag import FrameChoice, import_bag
from affordance_ros.synthetic import scenes

Msg = bag_storage.TYPESTORE.types
REPO = Path(__file__).resolve().parents[2]
DEMO_BAG = REPO / "bags" / "tabletop_demo"
IMAGE, COMPRESSED, DEPTH, INFO, LABELS = ("/cam/image", "/cam/image/compressed", "/cam/depth",
                                          "/cam/info", "/cam/mask")
START_NS = 1_700_000_000 * 10**9
PERIOD_NS = 200_000_000
SIDE = 28   # input 28, full mode: a 2x2 patch grid



def _header(stamp_ns: int):
    return Msg["std_msgs/msg/Header"](
        stamp=Msg["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id="cam_optical")


def image_msg(fields: ImageFields, stamp_ns: int):
    return Msg["sensor_msgs/msg/Image"](header=_header(stamp_ns), **fields.as_dict())


def compressed_msg(data: bytes, fmt: str, stamp_ns: int):
    return Msg["sensor_msgs/msg/CompressedImage"](header=_header(stamp_ns), format=fmt,
                                                  data=np.frombuffer(data, np.uint8))


def info_msg(camera: scenes.Camera, stamp_ns: int):
    roi = Msg["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False)
    return Msg["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns), height=camera.height, width=camera.width,
        distortion_model="plumb_bob", d=np.zeros(5), k=np.array(camera.k), r=np.eye(3).ravel(),
        p=np.zeros(12), binning_x=0, binning_y=0, roi=roi)


def write_bag(path: Path, frames: list[scenes.SceneFrame], storage: str = "mcap",
              colour=None, masks: dict[int, ImageFields] | None = None,
              depths: dict[int, ImageFields] | None = None, mask_offset_ns: int = 0) -> Path:
    """Per frame (every 200 ms): colour (``colour(i, frame)`` -> (topic, type, message) at
    the stamp; default rgb8 on IMAGE), depth 2 ms later, camera_info and a mask;
    ``masks`` / ``depths`` swap in other fields for frame i."""
    masks, depths = masks or {}, depths or {}
    with bag_storage.BagWriter(path, storage) as writer:
        for i, frame in enumerate(frames):
            stamp = START_NS + i * PERIOD_NS
            log = stamp + 10_000_000
            topic, msgtype, msg = colour(i, frame, stamp) if colour else \
                (IMAGE, bag_storage.IMAGE_TYPE, image_msg(rgb_to_fields(frame.rgb), stamp))
            writer.write_message(topic, msgtype, log, msg)
            writer.write_message(DEPTH, bag_storage.IMAGE_TYPE, log + 1_000_000, image_msg(
                depths.get(i, scalar_to_fields(frame.depth_mm)), stamp + 2_000_000))
            writer.write_message(INFO, bag_storage.CAMERA_INFO_TYPE, log,
                                 info_msg(frame.camera, stamp))
            writer.write_message(LABELS, bag_storage.IMAGE_TYPE, log + 2_000_000, image_msg(
                masks.get(i, scalar_to_fields(frame.mask)), stamp + mask_offset_ns))
    return path


@pytest.fixture(scope="module")
def frames() -> list[scenes.SceneFrame]:
    return list(scenes.sequence(5, n_scenes=1, frames_per_scene=4, width=128, height=96,
                                sweep=3.0))


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory, frames) -> Path:
    return write_bag(tmp_path_factory.mktemp("bag") / "scene", frames)


def bag_args(bag: Path, data: Path, *extra: str) -> list[str]:
    return ["import-bag", str(bag), str(data), "--image-topic", IMAGE, "--depth-topic", DEPTH,
            "--camera-info-topic", INFO, "--labels-topic", LABELS, *extra]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_frames_keep_depth_camera_info_and_mask_labels(tmp_path, frames, storage, capsys):
    bag = write_bag(tmp_path / "bag", frames, storage)
    data_dir = tmp_path / "data"
    assert cli.main(bag_args(bag, data_dir, "--object-id", "bench_01", "--split", "eval",
                             "--input-size", str(SIDE))) == 0
    out = capsys.readouterr().out
    assert f"{bag}:{IMAGE}@1700000000.200000000 -> images/bench_01_view1.png" in out
    assert "imported 1 objects (0 train, 1 eval), 4 images, 16 patch labels" in out
    data = DataDir(data_dir, (2, 2))
    assert data.preprocessing() == {"mode": "full", "input_size": SIDE}
    for k, frame in enumerate(frames):
        stem = f"bench_01_view{k}"
        assert np.array_equal(read_rgb(data_dir / "images" / f"{stem}.png"), frame.rgb)
        stored = cv2.imread(str(data_dir / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert stored.dtype == np.uint16 and np.array_equal(stored, frame.depth_mm)
        info = yaml.safe_load((data_dir / "camera_info" / f"{stem}.yaml").read_text())
        assert info["camera_matrix"]["data"] == pytest.approx(frame.camera.k)
        assert (info["image_width"], info["image_height"]) == (128, 96)
        mask = cv2.imread(str(data.region_file(f"images/{stem}.png")), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(mask, np.where(frame.mask >= 128, 255, 0))
        np.testing.assert_array_equal(data.label_grid(f"images/{stem}.png"),
                                      patch_labels(frame.mask >= 128, "full", SIDE))
    assert {label.rater_id for label in data.labels()} == {"bag_gt"}
    assert data.splits() == {"bench_01": "eval"}


RAW = list(_COLOUR_LAYOUT)
COMPRESSED_FORMATS = ["jpeg", "png", "rgb8; jpeg compressed bgr8", "rgb8; jpeg compressed rgb8"]


@pytest.mark.parametrize("encoding", RAW + COMPRESSED_FORMATS)
def test_every_encoding_the_node_accepts_is_stored_as_the_node_decodes_it(tmp_path, frames,
                                                                          encoding):
    """Raw frames are random bytes of each encoding; the stored image must read back as
    exactly what the node's decoder makes of the message."""
    rng = np.random.default_rng(3)
    messages = []

    def colour(i, frame, stamp):
        if encoding in _COLOUR_LAYOUT:
            dtype, channels = _COLOUR_LAYOUT[encoding]
            step = frame.rgb.shape[1] * np.dtype(dtype).itemsize * channels
            data = rng.integers(0, 256, frame.rgb.shape[0] * step, dtype=np.uint8).tobytes()
            msg = image_msg(ImageFields(frame.rgb.shape[0], frame.rgb.shape[1], encoding, 0,
                                        step, data), stamp)
            topic, msgtype = IMAGE, bag_storage.IMAGE_TYPE
        else:
            codec = ".png" if encoding == "png" else ".jpg"
            _, data = cv2.imencode(codec, frame.rgb[..., ::-1])
            msg = compressed_msg(data.tobytes(), encoding, stamp)
            topic, msgtype = COMPRESSED, bag_storage.COMPRESSED_TYPE
        messages.append(msg)
        return topic, msgtype, msg

    bag = write_bag(tmp_path / "bag", frames[:2], colour=colour)
    topic = IMAGE if encoding in _COLOUR_LAYOUT else COMPRESSED
    report = import_bag(bag, tmp_path / "data", "bench_01", image_topic=topic,
                        choice=FrameChoice(min_change=0), progress=False)
    for msg, (_, image_path) in zip(messages, report.mapping, strict=True):
        node_sees = image_to_rgb(msg) if topic == IMAGE else compressed_to_rgb(msg)
        assert np.array_equal(read_rgb(tmp_path / "data" / image_path), node_sees)
        # raw frames, and JPEG bytes that read back with swapped channels, become PNGs
        bytes_kept = encoding in ("jpeg", "png", "rgb8; jpeg compressed bgr8")
        assert image_path.endswith(".jpg" if bytes_kept and encoding != "png" else ".png")
        if bytes_kept:
            assert (tmp_path / "data" / image_path).read_bytes() == bytes(msg.data)


def test_frame_choice_window_every_near_duplicates_and_max_frames(tmp_path, frames):
    """Frames 0-3 move, 4-7 repeat frame 3 with sensor noise (a camera standing still),
    8-9 move again."""
    rng = np.random.default_rng(0)
    still = [scenes.SceneFrame(np.clip(frames[3].rgb + rng.normal(0, 3, frames[3].rgb.shape),
                                       0, 255).astype(np.uint8), frames[3].depth_mm,
                               frames[3].mask, frames[3].camera, frames[3].kinds)
             for _ in range(4)]
    moving = list(scenes.sequence(6, n_scenes=1, frames_per_scene=2, width=128, height=96))
    bag = write_bag(tmp_path / "bag", [*frames, *still, *moving])

    def chosen(choice: FrameChoice, name: str) -> list[int]:
        report = import_bag(bag, tmp_path / name, "bench_01", image_topic=IMAGE,
                            choice=choice, progress=False)
        return [round((float(source.rsplit("@", 1)[1]) - START_NS / 1e9) / 0.2)
                for source, _ in report.mapping]

    assert chosen(FrameChoice(), "a") == [0, 1, 2, 3, 8, 9]
    assert chosen(FrameChoice(min_change=0), "b") == list(range(10))
    # receive times are 0.2 s apart from the bag's first message; end is excluded
    assert chosen(FrameChoice(start=0.3, end=1.1, min_change=0), "c") == [2, 3, 4, 5]
    assert chosen(FrameChoice(start=0.4, end=1.0, min_change=0), "d") == [2, 3, 4]
    assert chosen(FrameChoice(every=0.5, min_change=0), "e") == [0, 3, 6, 9]
    assert chosen(FrameChoice(max_frames=4), "f") == [0, 2, 3, 9]   # spread over 6 kept
    # every first (0, 2, 4, 6, 8), then near-duplicates (6 repeats 4), then max-frames
    assert chosen(FrameChoice(every=0.3, max_frames=3), "g") == [0, 4, 8]


def test_bad_bag_input_answers_one_line_exit_2(tmp_path, frames, scene_bag, capsys):
    data_dir = tmp_path / "data"
    assert "topic /nope is not in the bag" in fail(
        capsys, ["import-bag", str(scene_bag), str(data_dir), "--image-topic", "/nope",
                 "--object-id", "bench_01"])
    assert "not <category>_<id>" in fail(
        capsys, ["import-bag", str(scene_bag), str(data_dir), "--image-topic", IMAGE,
                 "--object-id", "bench"])
    small = write_bag(tmp_path / "small", frames[:2], masks={
        1: scalar_to_fields(np.zeros((48, 64), np.uint8))})
    err = fail(capsys, bag_args(small, data_dir, "--object-id", "bench_01"))
    assert "the masks do not match the frames" in err and "64x48" in err
    late = write_bag(tmp_path / "late", frames[:2], mask_offset_ns=100_000_000)
    assert "no mask within 0.05 s of the frame stamped" in fail(
        capsys, bag_args(late, data_dir, "--object-id", "bench_01"))
    rgb = write_bag(tmp_path / "rgbmask", frames[:1], masks={0: rgb_to_fields(frames[0].rgb)})
    assert "label mask encoding 'rgb8'" in fail(
        capsys, bag_args(rgb, data_dir, "--object-id", "bench_01"))
    depth = write_bag(tmp_path / "depth", frames[:1], depths={
        0: scalar_to_fields(np.ones((10, 10), np.uint16))})
    assert "depth is 10x10, colour is 128x96" in fail(
        capsys, bag_args(depth, data_dir, "--object-id", "bench_01"))
    assert not data_dir.exists()

    assert cli.main(bag_args(scene_bag, data_dir, "--object-id", "bench_01", "--end",
                             "0.5")) == 0
    capsys.readouterr()
    before = directory_contents(data_dir)
    assert "annotated with full 224px, not full 448px" in fail(
        capsys, bag_args(scene_bag, data_dir, "--object-id", "bench_02", "--input-size",
                         "448"))
    assert "object 'bench_01' is already in" in fail(
        capsys, bag_args(scene_bag, data_dir, "--object-id", "bench_01"))
    err = fail(capsys, bag_args(scene_bag, data_dir, "--object-id", "bench_02"))
    assert f"{IMAGE}@1700000000.000000000: already imported as images/bench_01_view0.png" \
        in err   # overlapping ranges would put one frame in two objects (train and eval)
    assert "end 0 s: must be after start" in fail(
        capsys, bag_args(scene_bag, data_dir, "--object-id", "bench_02", "--end", "0"))
    elsewhere = tmp_path / "link"   # the same bag by another path is the same source
    elsewhere.symlink_to(scene_bag)
    storage_file = next(p for p in scene_bag.iterdir() if p.suffix in (".mcap", ".db3"))
    for same in (elsewhere, storage_file):
        assert "already imported as images/bench_01_view0.png" in fail(
            capsys, bag_args(same, data_dir, "--object-id", "bench_03", "--split", "eval"))
    assert directory_contents(data_dir) == before


@pytest.mark.parametrize("fx", [0.0, float("nan"), float("inf"), -100.0])
def test_a_camera_info_without_a_usable_k_aborts_the_import(tmp_path, frames, capsys, fx):
    """A NaN, infinite or negative fx is refused as a zero K is (was: NaN and inf went into
    the camera_info YAML as .nan / .inf without a word), and nothing is written."""
    bad = dataclasses.replace(frames[1], camera=dataclasses.replace(frames[1].camera, fx=fx))
    bag = write_bag(tmp_path / "bag", [frames[0], bad])
    data_dir = tmp_path / "data"
    err = fail(capsys, bag_args(bag, data_dir, "--object-id", "bench_01"))
    assert "camera_info K must be 9 values with finite positive fx, fy" in err, err
    assert not data_dir.exists()


def test_a_repeated_colour_stamp_is_imported_once_with_a_warning(tmp_path, frames, capsys):
    """Two colour frames with one header stamp (was: both imported, one source key for two
    images, which defeats 'a frame imported twice is refused', their depth paired
    arbitrarily): the first is kept, the second left out with a warning."""
    def colour(i, frame, stamp):
        same = START_NS + min(i, 1) * PERIOD_NS   # frames 1 and 2 share a stamp
        return IMAGE, bag_storage.IMAGE_TYPE, image_msg(rgb_to_fields(frame.rgb), same)

    bag = write_bag(tmp_path / "bag", frames[:3], colour=colour)
    data_dir = tmp_path / "data"
    assert cli.main(bag_args(bag, data_dir, "--object-id", "bench_01", "--input-size",
                             str(SIDE))) == 0
    out = capsys.readouterr().out
    assert "warning: 1 frames of /cam/image repeat an earlier frame's stamp (first " \
           "1700000000.200); each stamp is imported once, its first frame" in out, out
    assert "1 with the stamp of an earlier frame; 2 imported" in out
    sources = [row["source"] for row in rows(data_dir / "imports.csv")]
    assert len(sources) == len(set(sources)) == 2
    assert np.array_equal(read_rgb(data_dir / "images" / "bench_01_view1.png"), frames[1].rgb)


# -- all or nothing ----------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["moving the images", "merging the labels"])
def test_a_failure_in_the_middle_of_the_commit_leaves_data_as_it_was(tmp_path, scene_bag,
                                                                     monkeypatch, where):
    data_dir = tmp_path / "data"
    import_bag(scene_bag, data_dir, "bench_01", image_topic=IMAGE, labels_topic=LABELS,
               choice=FrameChoice(end=0.1), progress=False)
    before = directory_contents(data_dir)
    real = {"_place": dataimport._place, "write_bytes": dataimport.write_bytes}
    calls: dict[str, list] = {"_place": [], "write_bytes": []}
    # the commit moves 3 masks, merges the splits, moves 3 images, merges the labels
    fail_at = ("_place", 5) if where == "moving the images" else ("write_bytes", 2)

    def failing(name):
        def call(*args):
            calls[name].append(args[0])
            if (name, len(calls[name])) == fail_at:
                raise OSError(28, "No space left on device")
            return real[name](*args)
        return call

    for name in real:
        monkeypatch.setattr(dataimport, name, failing(name))
    with pytest.raises(OSError, match="No space left"):
        import_bag(scene_bag, data_dir, "bench_02", image_topic=IMAGE, labels_topic=LABELS,
                   choice=FrameChoice(start=0.1), progress=False)
    assert len(calls["_place"]) == (5 if where == "moving the images" else 6)
    assert directory_contents(data_dir) == before
    assert not list(data_dir.glob(".import-*"))


def test_ctrl_c_while_staging_leaves_nothing(tmp_path, scene_bag, monkeypatch):
    add_view = dataimport.DataImport.add_view
    calls = []

    def interrupted(self, *args, **kwargs):
        calls.append(args)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return add_view(self, *args, **kwargs)

    monkeypatch.setattr(dataimport.DataImport, "add_view", interrupted)
    with pytest.raises(KeyboardInterrupt):
        import_bag(scene_bag, tmp_path / "new", "bench_01", image_topic=IMAGE, progress=False)
    assert not (tmp_path / "new").exists()   # a directory the import made goes too
    photo(tmp_path / "src" / "mug_01" / "a.png", pattern(8, 8, 0))
    import_images(tmp_path / "src", tmp_path / "data", progress=False)
    before = directory_contents(tmp_path / "data")
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        import_bag(scene_bag, tmp_path / "data", "bench_01", image_topic=IMAGE,
                   progress=False)
    assert directory_contents(tmp_path / "data") == before
    assert not list((tmp_path / "data").glob(".import-*"))


def test_a_crashed_commit_is_finished_by_the_next_import(tmp_path, scene_bag, monkeypatch,
                                                         capsys):
    """A crash in the middle of a commit (here: the undo fails too) keeps the journal; the
    next import into the directory finishes that commit before its own."""
    data_dir = tmp_path / "data"
    place = dataimport._place
    calls = []

    def failing(staged: Path, target: Path) -> None:
        calls.append(target)
        if len(calls) == 8:   # 4 masks, preprocessing.json, 2 images in place
            raise OSError(5, "Input/output error")
        place(staged, target)

    def no_undo(self) -> None:
        raise OSError(5, "Input/output error")

    photo(tmp_path / "src" / "mug_01" / "a.png", pattern(8, 8, 0))
    import_images(tmp_path / "src", data_dir, progress=False)
    monkeypatch.setattr(dataimport, "_place", failing)
    monkeypatch.setattr(dataimport._Commit, "undo", no_undo)
    with pytest.raises(OSError, match="Input/output"):
        import_bag(scene_bag, data_dir, "bench_01", image_topic=IMAGE, labels_topic=LABELS,
                   progress=False)
    assert len(list(data_dir.glob(".import-*/COMMIT"))) == 1
    assert len(DataDir(data_dir).image_paths()) == 3     # half-written
    monkeypatch.undo()
    stale = data_dir / ".import-stale" / "files" / "images"
    stale.mkdir(parents=True)
    (stale / "x_01_view0.png").write_bytes(b"never committed")
    photo(tmp_path / "more" / "cup_01" / "a.png", pattern(8, 8, 1))
    assert cli.main(["import-images", str(tmp_path / "more"), str(data_dir)]) == 0
    out = capsys.readouterr().out
    assert "finished an import that was interrupted while committing" in out
    assert "removed an import that was interrupted before committing (.import-stale)" in out
    data = DataDir(data_dir)
    assert data.splits() == {"bench_01": "train", "cup_01": "train", "mug_01": "train"}
    assert len(data.image_paths()) == 6 and len(data.labels()) == 4 * 256
    assert len(rows(data_dir / "imports.csv")) == 6
    assert not list(data_dir.glob(".import-*"))


# -- collect and paint on frames of any size ---------------------------------------------------

DEMO_TOPICS = ["--image-topic", "/camera/color/image_raw/compressed",
               "--depth-topic", "/camera/aligned_depth_to_color/image_raw",
               "--camera-info-topic", "/camera/color/camera_info",
               "--labels-topic", "/ground_truth/graspable_mask"]


def test_demo_bag_to_a_trained_head_and_its_replay(tmp_path, tiny_dinov2_dir, capsys):
    """README workflow, own-robot door: scenes 1-2 of the demo bag as train, scene 3 as eval,
    simulated preferences from the mask labels, train, evaluate, replay with the head."""
    data = tmp_path / "demo"
    for scene, (start, end, split) in enumerate((("0", "2", "train"), ("2", "4", "train"),
                                                 ("4", None, "eval"))):
        window = ["--start", start] + (["--end", end] if end else [])
        assert cli.main(["import-bag", str(DEMO_BAG), str(data), *DEMO_TOPICS, *window,
                         "--object-id", f"tabletop_{scene:02d}", "--split", split]) == 0
        assert "10 imported" in capsys.readouterr().out
    images = DataDir(data).image_paths()
    assert len(images) == 30 and all(p.endswith(".jpg") for p in images)
    assert len(list((data / "depth").glob("*.png"))) == 30
    backbone = ["--backbone", str(tiny_dinov2_dir), "--device", "cpu", "--dtype", "float32"]
    head = tmp_path / "head.safetensors"
    assert cli.main(["collect", str(data), "--simulate-from",
                     str(data / "affordance_eval_allobjects.csv"), "--pairs", "80",
                     "--rater-id", "sim_a", *backbone]) == 0
    assert cli.main(["train", str(data), *backbone, "--epochs", "5", "-o", str(head)]) == 0
    assert cli.main(["evaluate", str(data), "--head", str(head), "--device", "cpu",
                     "--json", str(tmp_path / "eval.json")]) == 0
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["patch"]["eval"]["head"]["n_images"] == 10
    assert report["patch"]["train"]["head"]["n_images"] == 20
    # the label masks went to regions/, so the pixel-level metrics cover the bag's frames too
    assert report["pixel"]["eval"]["head"]["n_images"] == 10
    assert cli.main(["replay", str(DEMO_BAG), "-o", str(tmp_path / "replay"), *DEMO_TOPICS,
                     "--head", str(head), *backbone, "--json",
                     str(tmp_path / "replay.json")]) == 0
    out = capsys.readouterr().out
    assert "baseline: score_gap=" in out and "head: score_gap=" in out
    replay = json.loads((tmp_path / "replay.json").read_text())
    assert replay["frames"] == 30 and not replay["rejected"]
    assert replay["metrics"]["head"]["n_frames"] == 30
    prefs = rows(data / "preferences_train.csv")
    assert len(prefs) == 80 and {p["object_id"] for p in prefs} <= {"tabletop_00",
                                                                   "tabletop_01"}


def test_a_frame_imported_under_the_old_source_name_is_still_refused(tmp_path, scene_bag,
                                                                     capsys, monkeypatch):
    """imports.csv of an older import names a bag as it was typed (a relative path): the
    same bag typed the same way is refused, not imported again under the resolved name."""
    monkeypatch.chdir(scene_bag.parent)
    data_dir = tmp_path / "data"
    assert cli.main(bag_args(Path("scene"), data_dir, "--object-id", "bench_01", "--end",
                             "0.5")) == 0
    capsys.readouterr()
    imports = data_dir / "imports.csv"
    imports.write_text(imports.read_text().replace(f"{scene_bag.resolve()}:", "scene:"))
    assert f"scene:{IMAGE}@1700000000.000000000: already imported as " \
           "images/bench_01_view0.png" in fail(
               capsys, bag_args(Path("scene"), data_dir, "--object-id", "bench_02"))
