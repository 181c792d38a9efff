"""``skyherd target``: the desired formation, defined by an image.

* ``from-image PHOTO.png`` -- detect the markers in a photo of the desired formation (taken
  straight down, calibrated camera) and write the target file.
* ``render SCENARIO`` -- render the scenario's target formation (its world points, from its
  target camera pose) as that photo, with its camera file and the target file.
* ``snapshot`` -- take the live camera's current frame as the target (teach by showing);
  ``--apply`` also hands it to the running controller.

The target file is JSON: a :class:`~skyherd.protocol.messages.Target` (ids, calibrated image
points, the camera height of the photo). The controller loads it with ``--target FILE`` and
serves it to late joiners on a Zenoh queryable (``skyherd/<fleet>/controller/target``).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from skyherd.protocol.messages import Target

DEFAULT_DICTIONARY: str = "DICT_4X4_250"


class TargetError(ValueError):
    """A target that cannot be used; the message says why and what to do."""


# -- the file ---------------------------------------------------------------------------------
def target_json(target: Target) -> bytes:
    """A target file's content."""
    return msgspec.json.format(msgspec.json.encode(target), indent=2) + b"\n"


def save_target(target: Target, path: str | Path) -> Path:
    path = Path(path)
    path.write_bytes(target_json(target))
    return path


def load_target(path: str | Path) -> Target:
    """Read a target file; :class:`TargetError` names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise TargetError(f"{path}: no such target file (make one with `skyherd target from-image|render|snapshot`)")
    try:
        return msgspec.json.decode(path.read_bytes(), type=Target)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise TargetError(f"{path}: not a valid target file: {exc}") from None


def target_shape_m(target: Target, fleet_size: int) -> np.ndarray:
    """The formation in metres (plan frame, y up), one row per fleet robot id 0..N-1, NaN rows
    for robots absent from the target: what formation errors are measured against."""
    shape = np.full((fleet_size, 2), np.nan)
    ids = np.asarray(target.ids)
    ok = (ids >= 0) & (ids < fleet_size)
    shape[ids[ok], 0] = np.asarray(target.x)[ok] * target.height_m
    shape[ids[ok], 1] = -np.asarray(target.y)[ok] * target.height_m
    return shape


def target_from_markers(markers, height_m: float, source: str, size: tuple[int, int] | None = None,
                        min_markers: int = 2) -> Target:
    """A :class:`~skyherd.services.vision.Markers` frame -> Target, or a clear TargetError."""
    if markers.duplicates:
        raise TargetError(f"{source}: marker id(s) {markers.duplicates} appear more than once; each robot "
                          f"needs its own id")
    n = int(markers.ids.size)
    if n == 0:
        raise TargetError(f"{source}: no fleet markers found" + (
            f" (found only ids {markers.unknown}, not in the fleet)" if markers.unknown else
            " (is it the right ArUco dictionary, in focus, markers at least ~10 px across?)"))
    if n < min_markers:
        raise TargetError(f"{source}: found {n} marker(s) (id {markers.ids.tolist()}); a formation needs at "
                          f"least {min_markers}")
    if not height_m > 0:
        raise TargetError(f"{source}: the camera height must be > 0 m, got {height_m}")
    centres = markers.corners_px.mean(axis=1)
    w, h = size if size is not None else (None, None)
    return Target(ids=markers.ids.tolist(), x=markers.points[:, 0].tolist(), y=markers.points[:, 1].tolist(),
                  height_m=float(height_m), source=source, image_width=w, image_height=h,
                  pixels=[(float(u), float(v)) for u, v in centres])


def target_from_image(path: str | Path, camera, height_m: float, dictionary: str = DEFAULT_DICTIONARY,
                      fleet_ids=None, min_markers: int = 2, annotated: str | Path | None = None) -> Target:
    """Detect the markers of a photo of the desired formation; ``annotated``: also write the
    photo with what was found drawn on it (before any error, so a failed photo can be seen)."""
    import cv2

    from skyherd.sim.render import aruco_dictionary, dictionary_size

    from .vision import MarkerDetector

    path = Path(path)
    if not path.is_file():
        raise TargetError(f"{path}: no such image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise TargetError(f"{path}: not an image OpenCV can read")
    h, w = img.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise TargetError(f"{path}: the image is {w}x{h} but the camera file describes {camera.width}x"
                          f"{camera.height}; use the camera that took it")
    ids = range(dictionary_size(aruco_dictionary(dictionary))) if fleet_ids is None else fleet_ids
    markers = MarkerDetector(camera, ids, dictionary).detect(img)
    if annotated is not None:
        from .vision import annotate

        cv2.imwrite(str(annotated), annotate(img, markers))
    return target_from_markers(markers, height_m, str(path), (w, h), min_markers)


def render_target(scenario) -> tuple[np.ndarray, object, float, int]:
    """The scenario's target formation as a photo: ``(BGR image, CameraModel, height_m, robots)``."""
    from skyherd.sim.camera import CameraPose, unproject
    from skyherd.sim.render import Renderer
    from skyherd.sim.scenario import World

    from .vision import CameraModel

    world = World.from_scenario(scenario)
    t = scenario.target
    if t.camera is not None:
        cam = CameraPose(t.camera.x, t.camera.y, np.radians(t.camera.yaw_deg), t.camera.height_m)
    else:
        cam = CameraPose(0.0, 0.0, 0.0, world.target_height_m)
    ground = unproject(world.target_image, cam)  # the formation on the ground
    pose = np.column_stack([ground, np.zeros(world.n)])  # headings do not matter to a target
    v = scenario.vision
    renderer = Renderer(world.intrinsics, np.arange(world.n), v.dictionary, v.marker_size_m,
                        scenario.robots.footprint_radius_m, seed=scenario.seed)
    return renderer.render(pose, cam), CameraModel.from_intrinsics(world.intrinsics), cam.height, world.n


# -- the command ------------------------------------------------------------------------------
def _cmd_from_image(args: argparse.Namespace) -> int:
    from .vision import CameraModel

    camera = CameraModel.load(args.camera_file)
    ids = None if args.ids is None else _parse_ids(args.ids)
    annotated = Path(args.photo).with_suffix(".annotated.png") if args.annotate else None
    target = target_from_image(args.photo, camera, args.height_m, args.dictionary, ids, args.min_markers, annotated)
    if annotated is not None:
        print(f"{annotated}: what was detected")
    out = save_target(target, args.output or Path(args.photo).with_suffix(".target.json"))
    print(f"{out}: {len(target.ids)} robots (ids {_ids_text(target.ids)}), photographed from {target.height_m} m")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from skyherd.sim.scenario import load

    sc = load(args.scenario)
    img, camera, height, n = render_target(sc)
    png = Path(args.output or f"{sc.name}-target.png")
    if not cv2.imwrite(str(png), img):
        raise TargetError(f"{png}: could not write the image")
    cam_file = camera.save(png.with_suffix(".camera.yaml"))
    target = target_from_image(png, camera, height, sc.vision.dictionary, range(n))
    tfile = save_target(target, png.with_suffix(".target.json"))
    print(f"{png}: the target formation of {sc.name} ({len(target.ids)} robots), seen from {height} m\n"
          f"{cam_file}: its camera\n{tfile}: the target file detected from it")
    return 0


def _cmd_snapshot(args: argparse.Namespace) -> int:
    from skyherd.protocol.keys import Keys
    from skyherd.protocol.messages import Codec, Detections, Image

    from .runtime import Runtime, zenoh_config

    dets: dict[int, object] = {}  # recent frames by sequence number
    images: list = []
    try:
        rt = Runtime("target-snapshot", Keys(args.fleet), zenoh_config(args), connect_wait_s=0.0)
    except Exception as exc:  # zenoh raises its own error type when no router answers
        raise TargetError(f"cannot reach the Zenoh router ({exc}); is the stack up (`skyherd status`)?") from None

    lock = threading.Lock()

    def on_det(m, _k) -> None:
        with lock:
            dets[m.header.seq] = m
            if len(dets) > 300:
                dets.pop(min(dets))

    with rt:
        rt.subscribe(rt.keys.detections, Detections, on_det)
        rt.subscribe(rt.keys.camera_image, Image, lambda m, _k: images.append(m))
        end = time.monotonic() + args.timeout
        while not dets and time.monotonic() < end:
            time.sleep(0.02)
        if not dets:
            raise TargetError(f"no camera frame on {rt.keys.detections} within {args.timeout} s: is the stack up "
                              f"(`skyherd status`), and is --fleet right?")
        # A second of frames, then the one that shows the most robots (one frame can miss a
        # marker: blur, glare, a robot at the edge), preferring one whose picture we also have
        # (pixel sources publish a JPEG every few frames; a camera without pixels gives the
        # detections alone).
        settle_end = min(time.monotonic() + 1.0, end)
        while time.monotonic() < settle_end:
            time.sleep(0.02)
        with lock:
            seen = set().union(*(d.ids for d in dets.values()))
            most = max(len(d.ids) for d in dets.values())
            pictured = {i.header.seq for i in images}
            best = [q for q, d in dets.items() if len(d.ids) == most]
            seq = max((q for q in best if q in pictured), default=max(best))
            det = dets[seq]
            img = next((i for i in reversed(images) if i.header.seq == seq), None)
        missing = sorted(seen - set(det.ids))
        if missing:
            print(f"warning: frame {seq} shows {len(det.ids)} of the {len(seen)} robots seen in the last second "
                  f"(missing ids {_ids_text(missing)}); no frame showed them all", file=sys.stderr)
        if len(det.ids) < 2:
            raise TargetError(f"the live frame {det.header.seq} shows {len(det.ids)} robot(s); a formation needs "
                              f"at least 2")
        target = Target(ids=list(det.ids), x=list(det.x), y=list(det.y), height_m=det.height_m,
                        source=f"snapshot of live frame {det.header.seq}")
        out = save_target(target, args.output)
        print(f"{out}: {len(target.ids)} robots (ids {_ids_text(target.ids)}) from frame {det.header.seq}, "
              f"{det.height_m:.1f} m")
        if img is not None:
            png = Path(args.output).with_suffix(f".{img.encoding}")
            png.write_bytes(img.data)
            print(f"{png}: the camera image it was taken from")
        if args.apply:
            rt.session.put(rt.keys.target_set, Codec(Target).encode(target))
            time.sleep(0.2)  # let the put leave before the session closes
            print(f"handed to the controller on {rt.keys.target_set}")
    return 0


def _parse_ids(text: str) -> list[int]:
    """``"0-3,7"`` -> [0, 1, 2, 3, 7]."""
    out: list[int] = []
    try:
        for part in filter(None, text.split(",")):
            lo, _, hi = part.partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise TargetError(f"--ids {text!r}: expected a list like 0-3,7") from None
    return out


def _ids_text(ids: list[int]) -> str:
    return ", ".join(map(str, ids)) if len(ids) <= 12 else f"{ids[0]}..{ids[-1]}"


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    from .runtime import add_common_args

    parser = parser or argparse.ArgumentParser(prog="skyherd target", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="target_command", required=True, metavar="HOW")
    p = sub.add_parser("from-image", help="detect the markers of a photo of the desired formation")
    p.add_argument("photo", help="the image (PNG, JPEG, ...), taken straight down")
    p.add_argument("--camera-file", required=True, metavar="CAMERA.yaml",
                   help="the camera's intrinsics and distortion, OpenCV YAML (camera_matrix, distortion_coefficients, "
                        "image_width, image_height)")
    p.add_argument("--height-m", type=float, required=True, help="the camera's height above the robots when it took it")
    p.add_argument("--dictionary", default=DEFAULT_DICTIONARY, help=f"ArUco dictionary (default {DEFAULT_DICTIONARY})")
    p.add_argument("--ids", default=None, help="only these marker ids are robots, e.g. 0-19 (default: any)")
    p.add_argument("--min-markers", type=int, default=2, help="fewer markers than this is an error (default 2)")
    p.add_argument("-o", "--output", default=None, help="target file (default PHOTO.target.json)")
    p.add_argument("--annotate", action="store_true", help="also write PHOTO.annotated.png showing what was found")
    p.set_defaults(target_func=_cmd_from_image)
    p = sub.add_parser("render", help="render a scenario's target formation as a photo, and its target file")
    p.add_argument("scenario", help="built-in name or .toml path")
    p.add_argument("-o", "--output", default=None, metavar="FILE.png", help="image (default NAME-target.png)")
    p.set_defaults(target_func=_cmd_render)
    p = sub.add_parser("snapshot", help="take the live camera's current frame as the target")
    add_common_args(p, scenario=False)
    p.add_argument("-o", "--output", default="snapshot.target.json", help="target file (default snapshot.target.json)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="wait this long for a frame (default 5)")
    p.add_argument("--apply", action="store_true", help="also send it to the running controller")
    p.set_defaults(target_func=_cmd_snapshot)
    return parser


def main(argv: list[str] | None = None, args: argparse.Namespace | None = None) -> int:
    args = args or build_parser().parse_args(argv)
    try:
        return args.target_func(args)
    except (TargetError, ValueError) as exc:  # CameraFileError and ScenarioError are ValueErrors
        print(f"skyherd target: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
