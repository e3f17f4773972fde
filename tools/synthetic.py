"""A synthetic indoor scene with exact ground truth: a textured box room with a few boxes in it,
ray cast (numpy, vectorised per face) from a smooth handheld-like trajectory.

Everything is deterministic from the seed. World frame: metres, z up, floor at z = 0. Poses are
world-to-camera (R, t) like everywhere in the project; depth is float32 z-depth in metres, exact at
every pixel centre (it is cast at the output resolution; colour is cast at 2x and area-downsampled).

    scene = build_scene(seed=0)
    rgb, depth = render(scene, R, t, camera)
    path = make_synthetic_scene("out/", seed=0, num_frames=160)   # out/synthetic.txt, a `list` dataset
"""

from __future__ import annotations

import json
import string
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from imloc.core.atomic import atomic_open
from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, camera_center, project_points, rotmat_to_qvec
from tqdm import tqdm

LIST_NAME = "synthetic.txt"
FOLDER_VERSION = 1  # bump when the written files change, so cached folders are rendered again

default_conf = {
    "room_size": (6.0, 5.0, 3.0),  # x, y, z extent in metres, centred on x = y = 0
    "num_boxes": 4,
    "texels_per_metre": 300,  # enough for f = 500 at 2x supersampling from ~1.5 m
    "focal": 500.0,
    "supersample": 2,
    "map_every": 4,  # frames 0, 4, 8, ... are mapping images
    "query_offset": 2,  # frames 2, 6, 10, ... are queries
    "frames_per_loop": None,  # trajectory speed: one loop of the room per this many frames (None: all frames)
}

# Lighting baked into the textures (view-independent, so views stay photometrically consistent).
_LIGHT = np.array([0.4, -0.3, 2.8])
_AMBIENT = 0.5


@dataclass
class Face:
    """A textured rectangle: points `origin + u * axis_u + v * axis_v`, 0 <= u <= width, 0 <= v <= height,
    seen from the side its `normal` (axis_u x axis_v) points to. Texel (row, col) = (v, u) * texels_per_metre."""

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    width: float
    height: float
    texture: np.ndarray | None = None  # uint8 rows x cols x 3
    atlas_offset: tuple[int, int] = (0, 0)  # (col, row) of the texture in the scene atlas

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_u, self.axis_v)


@dataclass
class Scene:
    faces: list[Face]
    atlas: np.ndarray  # all face textures packed into one uint8 image, sampled with one remap
    texels_per_metre: float
    room_size: tuple[float, float, float]
    boxes: list[tuple[np.ndarray, np.ndarray]]  # (min corner, max corner) per box


# ---------------------------------------------------------------- geometry


def _room_faces(sx: float, sy: float, sz: float) -> list[Face]:
    """Floor, ceiling and four walls, normals pointing into the room."""
    x0, x1, y0, y1 = -sx / 2, sx / 2, -sy / 2, sy / 2
    e = np.eye(3)
    X, Y, Z = e[0], e[1], e[2]
    return [
        Face(np.array([x0, y0, 0.0]), X, Y, sx, sy),  # floor, normal +z
        Face(np.array([x0, y1, sz]), X, -Y, sx, sy),  # ceiling, normal -z
        Face(np.array([x0, y0, sz]), X, -Z, sx, sz),  # wall y = y0, normal +y
        Face(np.array([x1, y1, sz]), -X, -Z, sx, sz),  # wall y = y1, normal -y
        Face(np.array([x0, y1, sz]), -Y, -Z, sy, sz),  # wall x = x0, normal +x
        Face(np.array([x1, y0, sz]), Y, -Z, sy, sz),  # wall x = x1, normal -x
    ]


def _box_faces(lo: np.ndarray, hi: np.ndarray) -> list[Face]:
    """Top and four sides of a box standing on the floor, normals pointing out."""
    (x0, y0, _), (x1, y1, z1) = lo, hi
    dx, dy, dz = hi - lo
    e = np.eye(3)
    X, Y, Z = e[0], e[1], e[2]
    return [
        Face(np.array([x0, y1, z1]), X, -Y, dx, dy),  # top, normal +z
        Face(np.array([x0, y0, z1]), X, -Z, dx, dz),  # side y = y0, normal -y
        Face(np.array([x1, y1, z1]), -X, -Z, dx, dz),  # side y = y1, normal +y
        Face(np.array([x0, y1, z1]), -Y, -Z, dy, dz),  # side x = x0, normal -x
        Face(np.array([x1, y0, z1]), Y, -Z, dy, dz),  # side x = x1, normal +x
    ]


def _place_boxes(rng: np.random.Generator, room: tuple[float, float, float], num: int) -> list[tuple]:
    """Boxes along the walls (the camera moves through the middle), not overlapping each other."""
    sx, sy, _ = room
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    tries = 0
    while len(boxes) < num and tries < 200:
        tries += 1
        size = rng.uniform([0.4, 0.4, 0.3], [0.9, 0.9, 1.2])
        wall = rng.integers(4)
        gap = rng.uniform(0.05, 0.4)
        if wall < 2:  # along y = -sy/2 or y = +sy/2
            x = rng.uniform(-sx / 2 + 0.2, sx / 2 - 0.2 - size[0])
            y = -sy / 2 + gap if wall == 0 else sy / 2 - gap - size[1]
        else:
            y = rng.uniform(-sy / 2 + 0.2, sy / 2 - 0.2 - size[1])
            x = -sx / 2 + gap if wall == 2 else sx / 2 - gap - size[0]
        lo = np.array([x, y, 0.0])
        hi = lo + size
        if all(np.any(lo > b_hi + 0.1) or np.any(hi < b_lo - 0.1) for b_lo, b_hi in boxes):
            boxes.append((lo, hi))
    return boxes


# ---------------------------------------------------------------- textures


def _noise(rng: np.random.Generator, rows: int, cols: int, channels: int = 3, octaves: int = 6) -> np.ndarray:
    """Multi-scale value noise in [0, 1], rows x cols x channels (random grids at halving scales, bicubic)."""
    out = np.zeros((rows, cols, channels), np.float32)
    total = 0.0
    for k in range(octaves):
        cell = max(2, int(min(rows, cols) / 2 ** (k + 1)))
        grid = rng.random((rows // cell + 2, cols // cell + 2, channels), dtype=np.float32)
        amp = 0.6**k
        out += amp * cv2.resize(grid, (cols, rows), interpolation=cv2.INTER_CUBIC).reshape(rows, cols, channels)
        total += amp
    out *= 2.5 / total
    out += 0.5 - out.mean(axis=(0, 1))
    return np.clip(out, 0, 1, out=out)


def _random_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def _texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """Rich, non-periodic texture: coloured noise, blobs, shapes, strokes and glyphs."""
    base = _noise(rng, rows, cols)
    palette = 255 * rng.uniform(0.2, 1.0, (2, 3)).astype(np.float32)
    img = cv2.convertScaleAbs(base * (palette[0] - 0.6 * palette[1]) + 0.6 * palette[1])
    area_m2 = rows * cols / 300.0**2
    n_shapes = int(40 + 60 * area_m2)
    for _ in range(n_shapes):
        kind = rng.integers(5)
        c = (int(rng.integers(cols)), int(rng.integers(rows)))
        r = int(rng.integers(4, max(6, min(rows, cols) // 6)))
        colour = _random_colour(rng)
        if kind == 0:
            cv2.circle(img, c, r, colour, -1 if rng.random() < 0.7 else int(rng.integers(1, 5)), cv2.LINE_AA)
        elif kind == 1:
            p2 = (c[0] + int(rng.integers(-2 * r, 2 * r)), c[1] + int(rng.integers(-2 * r, 2 * r)))
            cv2.rectangle(img, c, p2, colour, -1 if rng.random() < 0.6 else int(rng.integers(1, 5)), cv2.LINE_AA)
        elif kind == 2:
            axes = (r, max(2, int(r * rng.uniform(0.2, 1.0))))
            cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 3:
            pts = (np.array(c) + rng.integers(-r, r + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        else:
            pts = (np.array(c) + np.cumsum(rng.integers(-r, r + 1, (6, 2)), 0)).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
    fonts = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX]
    letters = string.ascii_letters + string.digits
    for _ in range(int(10 + 25 * area_m2)):
        text = "".join(rng.choice(list(letters), int(rng.integers(2, 9))))
        org = (int(rng.integers(cols)), int(rng.integers(rows)))
        scale = float(rng.uniform(0.6, 2.5))
        cv2.putText(img, text, org, fonts[rng.integers(len(fonts))], scale, _random_colour(rng),
                    int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def _bake_lighting(face: Face, tex: np.ndarray, tpm: float) -> np.ndarray:
    """Diffuse point-light shading from each texel's world position (computed on a coarse grid: it is smooth)."""
    rows, cols = tex.shape[:2]
    step = 8
    v, u = np.mgrid[0 : rows + step : step, 0 : cols + step : step].astype(np.float64)
    pts = face.origin + (u[..., None] + 0.5) / tpm * face.axis_u + (v[..., None] + 0.5) / tpm * face.axis_v
    to_light = _LIGHT - pts
    dist = np.linalg.norm(to_light, axis=-1)
    lambert = np.clip((to_light @ face.normal) / dist, 0, 1)
    shade = (_AMBIENT + (1 - _AMBIENT) * lambert * np.minimum(1.0, 6.0 / dist**2)).astype(np.float32)
    # Upsample the coarse grid (within a texel of aligned; view-independent, so any offset is harmless).
    shade = cv2.resize(shade, (shade.shape[1] * step, shade.shape[0] * step), interpolation=cv2.INTER_LINEAR)
    shade = shade[step // 2 : step // 2 + rows, step // 2 : step // 2 + cols]
    return cv2.convertScaleAbs(tex.astype(np.float32) * shade[..., None])


def _pack_atlas(faces: list[Face]) -> np.ndarray:
    """Shelf-pack the face textures into one image (1 px border replicated so bilinear lookups stay inside)."""
    width = max(4096, max(f.texture.shape[1] + 2 for f in faces))
    x = y = shelf = 0
    places = []
    for f in faces:
        h, w = f.texture.shape[0] + 2, f.texture.shape[1] + 2
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        places.append((x, y))
        x, shelf = x + w, max(shelf, h)
    atlas = np.zeros((y + shelf, width, 3), np.uint8)
    for f, (x, y) in zip(faces, places):
        h, w = f.texture.shape[:2]
        atlas[y : y + h + 2, x : x + w + 2] = cv2.copyMakeBorder(f.texture, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
        f.atlas_offset = (x + 1, y + 1)
    return atlas


def build_scene(seed: int = 0, conf: dict | None = None) -> Scene:
    """The room, its boxes and their textures, deterministic from `seed`."""
    conf = merge_conf(default_conf, conf, "synthetic", name="synthetic scene")
    rng = np.random.default_rng(seed)
    room = tuple(float(v) for v in conf["room_size"])
    boxes = _place_boxes(rng, room, int(conf["num_boxes"]))
    faces = _room_faces(*room)
    for lo, hi in boxes:
        faces += _box_faces(lo, hi)
    tpm = float(conf["texels_per_metre"])
    for f in faces:
        rows, cols = max(8, int(np.ceil(f.height * tpm))), max(8, int(np.ceil(f.width * tpm)))
        # Drawn upright in (row, col) = (v, u), the texture would read mirrored from the normal's side.
        f.texture = _bake_lighting(f, np.ascontiguousarray(_texture(rng, rows, cols)[:, ::-1]), tpm)
    atlas = _pack_atlas(faces)
    return Scene(faces, atlas, tpm, room, boxes)


# ---------------------------------------------------------------- rendering


def _face_window(f: Face, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int, near: float = 1e-3):
    """Pixel window (x0, x1, y0, y1) that can see face `f`, or None: the face clipped to z >= near, projected."""
    corners = [f.origin, f.origin + f.width * f.axis_u, f.origin + f.width * f.axis_u + f.height * f.axis_v,
               f.origin + f.height * f.axis_v]
    cam = [R @ c + t for c in corners]
    kept = []
    for a, b in zip(cam, cam[1:] + cam[:1]):  # Sutherland-Hodgman against the plane z = near
        if a[2] >= near:
            kept.append(a)
        if (a[2] >= near) != (b[2] >= near):
            kept.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    if not kept:
        return None
    pts = np.array(kept)
    x, y = project_points(pts, K).T
    x0, x1 = max(0, int(np.floor(x.min())) - 1), min(width, int(np.ceil(x.max())) + 2)
    y0, y1 = max(0, int(np.floor(y.min())) - 1), min(height, int(np.ceil(y.max())) + 2)
    return (x0, x1, y0, y1) if x0 < x1 and y0 < y1 else None


def _cast(scene: Scene, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int):
    """Nearest face hit at every pixel centre: (depth [H, W] float32 (inf = no hit), atlas x, atlas y)."""
    centre = camera_center(R, t)
    # The ray through pixel (x, y) is d = Camera.unproject((x, y)) = (dx(x), dy(y), 1), so its z-depth at the hit is
    # the ray parameter itself; dot products of d with any direction are separable in x, y: one row and one column.
    pinhole = Camera("PINHOLE", width, height, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    dx_all = pinhole.unproject(np.stack([np.arange(width), np.zeros(width)], 1).astype(np.float64))[:, 0]
    dy_all = pinhole.unproject(np.stack([np.zeros(height), np.arange(height)], 1).astype(np.float64))[:, 1]
    depth = np.full((height, width), np.inf, np.float32)
    map_x = np.zeros((height, width), np.float32)
    map_y = np.zeros((height, width), np.float32)
    tpm = scene.texels_per_metre
    for f in scene.faces:
        s = float(f.normal @ (f.origin - centre))
        if s >= 0:  # camera behind the face: back-face culled
            continue
        window = _face_window(f, R, t, K, width, height)
        if window is None:  # outside the view
            continue
        x0, x1, y0, y1 = window
        dx, dy = dx_all[None, x0:x1], dy_all[y0:y1, None]

        def dot(w, dx=dx, dy=dy):
            wc = R @ w  # direction in camera coordinates
            return (wc[0] * dx).astype(np.float32) + (wc[1] * dy + wc[2]).astype(np.float32)

        nr = dot(f.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(s) / nr
        d_win, mx_win, my_win = depth[y0:y1, x0:x1], map_x[y0:y1, x0:x1], map_y[y0:y1, x0:x1]  # views
        hit = (nr < 0) & (z < d_win)
        rel = centre - f.origin
        u = np.float32(f.axis_u @ rel) + z * dot(f.axis_u)
        v = np.float32(f.axis_v @ rel) + z * dot(f.axis_v)
        hit &= (u >= 0) & (u <= f.width) & (v >= 0) & (v <= f.height)
        d_win[hit] = z[hit]
        # Texel centres sit at (i + 0.5) / tpm, hence the half-texel shift.
        mx_win[hit] = u[hit] * tpm - 0.5 + f.atlas_offset[0]
        my_win[hit] = v[hit] * tpm - 0.5 + f.atlas_offset[1]
    return depth, map_x, map_y


def render(scene: Scene, R: np.ndarray, t: np.ndarray, camera: Camera, supersample: int = 2):
    """(rgb uint8 H x W x 3, depth float32 H x W metres, 0 = no surface) of one view; depth is exact at pixel
    centres, colour is the average of `supersample`^2 samples per pixel."""
    if camera.has_distortion:
        raise InputError("the synthetic renderer supports distortion-free cameras only")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    W, H = camera.width, camera.height
    depth, _, _ = _cast(scene, R, t, camera.K, W, H)
    big = camera.scaled(W * supersample, H * supersample)
    _, map_x, map_y = _cast(scene, R, t, big.K, big.width, big.height)
    rgb = cv2.remap(scene.atlas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if supersample > 1:
        rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    depth[~np.isfinite(depth)] = 0.0
    return rgb, depth


# ---------------------------------------------------------------- trajectory


def look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera rotation of a camera looking along `forward` (camera y points down, world z up)."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, f])


def trajectory(
    num_frames: int, seed: int = 0, room_size=default_conf["room_size"], frames_per_loop: int | None = None
) -> list[tuple]:
    """A smooth closed walk through the middle of the room looking out at the walls, with handheld wobble:
    one loop per `frames_per_loop` frames (default `num_frames`: one loop). Returns world-to-camera (R, t) per frame."""
    rng = np.random.default_rng(seed + 7919)
    sx, sy, _ = room_size
    phase = rng.uniform(0, 2 * np.pi, 8)
    poses = []
    for k in range(num_frames):
        a = 2 * np.pi * k / (frames_per_loop or num_frames)
        pos = np.array([
            0.16 * sx * np.cos(a) + 0.04 * sx * np.sin(3 * a + phase[0]),
            0.16 * sy * np.sin(a) + 0.04 * sy * np.sin(2 * a + phase[1]),
            1.45 + 0.12 * np.sin(2 * a + phase[2]),
        ])
        yaw = a + 0.2 * np.sin(2 * a + phase[3]) + 0.05 * np.sin(5 * a + phase[4])
        pitch = -0.2 + 0.12 * np.sin(3 * a + phase[5])
        roll = 0.05 * np.sin(4 * a + phase[6])
        forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        R = look_rotation(forward, roll)
        poses.append((R, -R @ pos))
    return poses


# ---------------------------------------------------------------- dataset folder


def make_synthetic_scene(
    out_dir: str | Path,
    seed: int = 0,
    num_frames: int = 160,
    size: tuple[int, int] = (640, 480),
    conf: dict | None = None,
    progress: bool = True,
) -> Path:
    """Render the scene into `out_dir` as a `list` dataset and return the list file (`imloc pack LIST --format
    list` reads it). Of the `num_frames` trajectory frames, 0, 4, 8, ... are mapping images and 2, 6, 10, ...
    queries (only those are rendered). A folder completed with the same arguments is reused as is."""
    conf = merge_conf(default_conf, conf, "synthetic", name="synthetic scene")
    out_dir = Path(out_dir)
    width, height = int(size[0]), int(size[1])
    if num_frames < conf["map_every"] or width < 16 or height < 16:
        raise InputError(f"synthetic scene too small: {num_frames} frames at {width}x{height}")
    params = {"version": FOLDER_VERSION, "seed": seed, "num_frames": num_frames, "size": [width, height], "conf": conf}
    params = json.loads(json.dumps(params))  # tuples -> lists, as read back from the stamp
    stamp, list_path = out_dir / "synthetic.json", out_dir / LIST_NAME
    if list_path.is_file() and _read_json(stamp).get("params") == params:
        return list_path
    f = conf["focal"] * width / 640.0
    camera = Camera("PINHOLE", width, height, (f, f, (width - 1) / 2, (height - 1) / 2))
    every, offset = int(conf["map_every"]), int(conf["query_offset"]) % int(conf["map_every"])
    roles = {k: "mapping" if k % every == 0 else "query" for k in range(num_frames) if k % every in (0, offset)}
    if offset == 0:
        raise InputError("query_offset must not be a multiple of map_every (queries would be mapping images)")
    scene = build_scene(seed, conf)
    poses = trajectory(num_frames, seed, scene.room_size, conf["frames_per_loop"])
    for sub in ("images", "depth"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    list_path.unlink(missing_ok=True)  # a half-written folder must not look complete
    cam = f"{camera.model} {width} {height} " + " ".join(f"{v:.10g}" for v in camera.params)
    lines = ["# synthetic room (imloc.tools.synthetic): ROLE NAME IMAGE MODEL W H PARAMS QW QX QY QZ TX TY TZ DEPTH"]
    for k in tqdm(sorted(roles), desc="rendering synthetic scene", unit="frame", disable=not progress):
        R, t = poses[k]
        rgb, depth = render(scene, R, t, camera, int(conf["supersample"]))
        name = f"frame-{k:04d}"
        image_rel, depth_rel = f"images/{name}.png", f"depth/{name}.npy"
        cv2.imwrite(str(out_dir / image_rel), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        np.save(out_dir / depth_rel, depth)
        pose = " ".join(f"{v:.12g}" for v in [*rotmat_to_qvec(R), *t])
        lines.append(f"{roles[k]} {name} {image_rel} {cam} {pose} {depth_rel}")
    stamp.write_text(json.dumps({"params": params, "camera": camera.to_dict()}, indent=1) + "\n")
    with atomic_open(list_path) as f:  # written last: the list exists only once every file it names does
        f.write("\n".join(lines) + "\n")
    return list_path


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


# ---------------------------------------------------------------- lens distortion

LENS_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")


def lens_camera(pinhole: Camera, model: str, coefficients: tuple[float, ...]) -> Camera:
    """The `model` camera (same size and principal point) whose image lies inside `pinhole`'s field of view:
    its focal length is the pinhole's, scaled up until no distorted pixel's ray leaves the pinhole image."""
    if model not in LENS_MODELS:
        raise InputError(f"lens model must be one of {', '.join(LENS_MODELS)}, got {model!r}")
    if pinhole.model not in ("PINHOLE", "SIMPLE_PINHOLE"):
        raise InputError(f"the source camera must be a pinhole, got {pinhole.model}")
    K = pinhole.K
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    coefficients = tuple(float(v) for v in coefficients)

    def make(scale: float) -> Camera:
        if model == "OPENCV":
            return Camera(model, pinhole.width, pinhole.height, (fx * scale, fy * scale, cx, cy) + coefficients)
        if fx != fy:
            raise InputError(f"{model} has one focal length; the source camera has fx {fx} != fy {fy}")
        return Camera(model, pinhole.width, pinhole.height, (fx * scale, cx, cy) + coefficients)

    w, h = pinhole.width, pinhole.height
    border = np.concatenate([np.stack([np.arange(w), np.zeros(w)], 1), np.stack([np.arange(w), np.full(w, h - 1)], 1),
                             np.stack([np.zeros(h), np.arange(h)], 1), np.stack([np.full(h, w - 1), np.arange(h)], 1)])

    def inside(scale: float) -> bool:
        src = _source_pixels(border, make(scale), pinhole)
        return bool(np.all((src >= -0.5) & (src <= [w - 0.5, h - 0.5])))

    lo, hi = 1.0, 1.0
    while not inside(hi):  # a barrel lens sees more than the pinhole at the same focal length
        lo, hi = hi, hi * 1.25
        if hi > 8:
            raise InputError(f"lens {model} {coefficients} is too strong to render from a pinhole view")
    for _ in range(30 if hi > 1 else 0):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if inside(mid) else (mid, hi)
    return make(hi)


def _source_pixels(xy: np.ndarray, lens: Camera, pinhole: Camera) -> np.ndarray:
    """Pixels of `pinhole` on the rays of the `lens` camera's pixels `xy [N, 2]` (converged inverse distortion)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    und = cv2.undistortPoints(np.asarray(xy, np.float64).reshape(-1, 1, 2), lens.K,
                              np.array(lens.distortion, np.float64), None, None, pinhole.K, crit)
    return und.reshape(-1, 2)


def distort_views(rgb: np.ndarray, depth: np.ndarray | None, pinhole: Camera, lens: Camera):
    """(rgb, depth) of a pinhole view resampled into the `lens` camera (same size): colour bilinear, depth at the
    nearest pinhole pixel (z-depth does not change along a ray; off by at most half a pinhole pixel's ray)."""
    h, w = lens.height, lens.width
    ys, xs = np.mgrid[0:h, 0:w]
    src = _source_pixels(np.stack([xs.ravel(), ys.ravel()], 1), lens, pinhole).reshape(h, w, 2).astype(np.float32)
    out = cv2.remap(rgb, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if depth is None:
        return out, None
    return out, cv2.remap(depth, src[..., 0], src[..., 1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)


class _LensView:
    """A pinhole frame's image and depth through a lens, resampled once for both (the writer loads each once)."""

    def __init__(self, frame, lens: Camera):
        self.frame, self.lens, self._views = frame, lens, None

    def views(self) -> tuple:
        if self._views is None:
            self._views = distort_views(self.frame.load_image(), self.frame.load_depth(), self.frame.camera, self.lens)
        return self._views

    def image(self) -> np.ndarray:
        return self.views()[0]

    def depth(self) -> np.ndarray | None:
        depth = self.views()[1]
        self._views = None  # the writer reads the depth last: do not hold every frame's pixels
        return depth


def make_distorted_scene(list_path: str | Path, out_dir: str | Path, model: str, coefficients: tuple[float, ...],
                         name: str = LIST_NAME) -> Path:
    """A `list` dataset in `out_dir`: every frame of the pinhole `list` dataset at `list_path` (e.g. from
    `make_synthetic_scene`) seen through a `model` lens with `coefficients` (SIMPLE_RADIAL k; RADIAL k1 k2;
    OPENCV k1 k2 p1 p2), `lens_camera` per camera; same poses; depth (if any) resampled alike."""
    from dataclasses import replace

    from imloc.maps.readers.base import Frame
    from imloc.maps.readers.listfile import read_list, write_list

    @dataclass
    class LensFrame(Frame):
        view: _LensView | None = None

        def load_image(self, min_side: int | None = None) -> np.ndarray:
            return self.view.image()  # at the lens camera's size (allowed whatever `min_side`)

    dataset = read_list(Path(list_path))
    lenses: dict[Camera, Camera] = {}

    def through_lens(f) -> Frame:
        if f.camera not in lenses:
            lenses[f.camera] = lens_camera(f.camera, model, coefficients)
        lens = lenses[f.camera]
        view = _LensView(f, lens)
        return LensFrame(f.name, f.image_path, lens, f.R, f.t, view.depth if f.depth_loader else None, view=view)

    distorted = replace(dataset, mapping=[through_lens(f) for f in dataset.mapping],
                        queries=[through_lens(f) for f in dataset.queries])
    return write_list(distorted, Path(out_dir), name)
