"""Procedural agricultural datasets (thesis §3.2.1), deterministic from a seed.

    python models/zoo/datasets.py [--out models/.cache/data] [--seed 0] [--scale 1.0]

writes, under OUT:

* ``tomato/``  — 1280×720 greenhouse scenes of a plant wall split into 300×300 tiles with
  20 % overlap (§3.2.1.1); tomatoes in the four ripeness classes of the USDA chart
  (Green, Turning, Light Red, Red) as shaded, specular ellipsoids in trusses, leaves and
  stems occluding them partly, dark and sunlit scenes, sensor noise and blur.
* ``vineyard/`` — 1280×720 vineyard scenes: vine trunks and grape bunches at two growth
  stages (``tiny_grape_bunch``: berry-corn size, ``medium_grape_bunch``: berry-closed), split
  like the tomato scenes (VineSet, §3.2.1.2).
* ``rg2c/`` — 32×32 chunks of red-grape vineyard scenes, cut without overlap and labelled
  ``grape`` / ``no_grape`` (RG2C, §3.2.1.3) in an image-directory layout
  (``train/grape/…``). Colour alone does not separate the classes: the vines' leaves turn
  red in the grapes' hue, berries range from red to blue-black, shade and dark soil clods
  darken whole chunks, and the negatives are drawn mostly from the hard places (red leaves,
  the edges of bunches). Drawn from its own random stream (``--only rg2c`` regenerates it
  alone).

Detection sets: ``images/<split>/*.png`` and Pascal VOC XML in ``annotations/<split>/``, with
``train``, ``val``, ``test`` split by *scene* (tiles of one scene never straddle splits) and
``calib`` (a subset of train tiles for post-training quantisation). Boxes are the visible
extent of each object, clipped to the tile; an object less than 40 % visible in a tile is
marked ``difficult``, less than 10 % is dropped. Tiles with no object are dropped from
train and val (as the thesis discarded empty splits) and kept in test.
"""
import argparse
import os
import shutil
import xml.etree.ElementTree as ET

import numpy as np
from PIL import Image, ImageFilter

TILE, OVERLAP = 300, 0.2
W, H = 1280, 720

# USDA fresh-tomato colour chart, simplified to the four classes of the thesis (fig. 3.6):
# base colour and the colour of the patch that grows from the blossom end
TOMATO = {
    "Green": ((88, 148, 52), (110, 160, 60), 0.0),
    "Turning": ((110, 160, 58), (222, 196, 70), 0.2),  # 10–30 % yellow
    "Light Red": ((226, 120, 64), (214, 58, 40), 0.75),  # 60–90 % red
    "Red": ((196, 32, 28), (176, 22, 24), 1.0),  # 90–100 % red
}
TOMATO_CLASSES = list(TOMATO)
VINE_CLASSES = ["tiny_grape_bunch", "medium_grape_bunch", "trunk"]


def tile_origins(size, tile=TILE, overlap=OVERLAP):
    """Tile origins along one axis: stride tile·(1 − overlap), the last tile flush with the
    edge, so adjacent tiles overlap by at least `overlap`."""
    stride = int(round(tile * (1 - overlap)))
    xs = list(range(0, max(size - tile, 0) + 1, stride))
    if xs[-1] + tile < size:
        xs.append(size - tile)
    return xs


class Canvas:
    """An RGB float image with a per-pixel owner map (which object is visible where) and
    each object's area as painted, before what is painted over it later (`area`; an
    object's paints come one after another)."""

    def __init__(self, w, h):
        self.img = np.zeros((h, w, 3), np.float32)
        self.owner = np.full((h, w), -1, np.int32)
        self.area = {}

    def paint(self, y0, x0, mask, colour, owner=-1):
        """Paints `colour` (h×w×3 or 3) where `mask` (h×w, float alpha) is set, at (y0, x0)."""
        h, w = mask.shape
        H_, W_ = self.owner.shape
        ya, xa = max(y0, 0), max(x0, 0)
        yb, xb = min(y0 + h, H_), min(x0 + w, W_)
        if ya >= yb or xa >= xb:
            return
        m = mask[ya - y0 : yb - y0, xa - x0 : xb - x0]
        c = colour if np.ndim(colour) == 1 else colour[ya - y0 : yb - y0, xa - x0 : xb - x0]
        region = self.img[ya:yb, xa:xb]
        region[:] = region * (1 - m[..., None]) + np.asarray(c, np.float32) * m[..., None]
        solid = m > 0.5
        own = self.owner[ya:yb, xa:xb]
        if owner >= 0:
            # the object's unoccluded extent: pixels it did not own yet (a bunch's berries
            # overlap each other, and counting each berry's own disc counted those twice)
            self.area[owner] = self.area.get(owner, 0) + int((solid & (own != owner)).sum())
        own[solid] = owner


def ellipse_mask(rx, ry, angle):
    """Soft elliptical mask and the unit-sphere normals inside it."""
    r = int(np.ceil(max(rx, ry))) + 2
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float32)
    c, s = np.cos(angle), np.sin(angle)
    u = (xx * c + yy * s) / rx
    v = (-xx * s + yy * c) / ry
    d = np.sqrt(u * u + v * v)
    mask = np.clip((1.0 - d) * min(rx, ry), 0, 1)
    nz = np.sqrt(np.clip(1 - u * u - v * v, 0, 1))
    return mask, u, v, nz, r


def shaded(base, patch, fraction, u, v, nz, light, rng, specular=True):
    """Lambert + Blinn shading of an ellipsoid, with a ripening patch covering `fraction`
    of the surface from a random side."""
    lx, ly, lz = light
    lam = np.clip(u * lx + v * ly + nz * lz, 0, 1)
    ang = rng.uniform(0, 2 * np.pi)
    t = u * np.cos(ang) + v * np.sin(ang)  # -1 … 1 across the fruit
    cut = 1 - 2 * fraction
    blend = np.clip((t - cut) * 4 + 0.5, 0, 1)[..., None]
    colour = np.asarray(base, np.float32) * (1 - blend) + np.asarray(patch, np.float32) * blend
    out = colour * (0.35 + 0.75 * lam[..., None])
    if specular:
        hx, hy, hz = lx, ly, lz + 1
        n = np.sqrt(hx * hx + hy * hy + hz * hz)
        spec = np.clip(u * hx / n + v * hy / n + nz * hz / n, 0, 1) ** 60
        out = out + 255 * 0.55 * spec[..., None]
    return out


def leaf(canvas, rng, cx, cy, size, shade):
    rx, ry = size, size * rng.uniform(0.3, 0.5)
    mask, u, v, nz, r = ellipse_mask(rx, ry, rng.uniform(0, np.pi))
    green = np.array([50, 110, 40]) * shade * rng.uniform(0.7, 1.2)
    col = green * (0.7 + 0.4 * nz[..., None]) + rng.normal(0, 6, (1, 1, 3))
    canvas.paint(int(cy) - r, int(cx) - r, mask, col)


def stem(canvas, rng, x, y0, y1, width, colour):
    h = y1 - y0
    xs = x + np.cumsum(rng.normal(0, 0.8, h))
    for i, yy in enumerate(range(y0, y1)):
        xa = int(xs[i] - width / 2)
        m = np.ones((1, width), np.float32)
        canvas.paint(yy, xa, m, colour)


def finish(img, rng, brightness):
    """Lighting, sensor noise and blur; returns uint8."""
    img = img * brightness
    img = img + rng.normal(0, rng.uniform(2, 8), img.shape)
    im = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    radius = rng.uniform(0, 1.3)
    if radius > 0.3:
        im = im.filter(ImageFilter.GaussianBlur(radius))
    return im


def tomato_scene(rng):
    cv = Canvas(W, H)
    # background: soil, plastic and far foliage
    grad = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
    cv.img[:] = (np.array([70, 90, 60]) * (1 - grad) + np.array([60, 55, 45]) * grad) * rng.uniform(0.7, 1.1)
    for _ in range(int(rng.integers(120, 220))):
        leaf(cv, rng, rng.uniform(0, W), rng.uniform(0, H), rng.uniform(15, 45), 0.6)
    for x in rng.uniform(0, W, int(rng.integers(3, 7))):
        stem(cv, rng, int(x), 0, H, int(rng.integers(4, 9)), np.array([70, 105, 45]))
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, -0.2), 0.8])
    light /= np.linalg.norm(light)
    objects = []
    for _ in range(int(rng.integers(4, 9))):  # trusses
        tx, ty = rng.uniform(60, W - 60), rng.uniform(60, H - 60)
        stage = rng.choice(len(TOMATO_CLASSES), p=[0.35, 0.2, 0.2, 0.25])
        for _ in range(int(rng.integers(1, 6))):
            s = stage if rng.uniform() < 0.7 else int(np.clip(stage + rng.choice([-1, 1]), 0, 3))
            base, patch, frac = TOMATO[TOMATO_CLASSES[s]]
            frac = float(np.clip(frac + rng.normal(0, 0.05), 0, 1))
            rx = rng.uniform(16, 42)
            ry = rx * rng.uniform(0.85, 1.0)
            cx, cy = tx + rng.normal(0, 35), ty + rng.normal(0, 30)
            mask, u, v, nz, r = ellipse_mask(rx, ry, rng.uniform(0, np.pi))
            col = shaded(base, patch, frac, u, v, nz, light, rng)
            oid = len(objects)
            cv.paint(int(cy) - r, int(cx) - r, mask, col, owner=oid)
            objects.append(TOMATO_CLASSES[s])
    # occluding leaves in front
    for _ in range(int(rng.integers(15, 40))):
        leaf(cv, rng, rng.uniform(0, W), rng.uniform(0, H), rng.uniform(12, 40), 1.0)
    brightness = rng.choice([rng.uniform(0.45, 0.75), rng.uniform(0.9, 1.1), rng.uniform(1.15, 1.4)])
    return finish(cv.img, rng, brightness), cv, objects


def grape_bunch(cv, rng, cx, cy, size, berry, colour, oid, light):
    """An inverted-cone cluster of shaded berries."""
    n = int(size * size / (berry * berry) * 0.9)
    for _ in range(max(n, 6)):
        t = rng.uniform(0, 1) ** 0.8  # 0 at the top, 1 at the tip
        half = size * 0.5 * (1 - 0.8 * t)
        x = cx + rng.uniform(-half, half)
        y = cy - size * 0.5 + t * size * 1.2
        r = berry * rng.uniform(0.85, 1.15)
        mask, u, v, nz, rr = ellipse_mask(r, r, 0.0)
        col = shaded(colour, colour, 0.0, u, v, nz, light, rng)
        cv.paint(int(y) - rr, int(x) - rr, mask, col, owner=oid)


def sky_and_soil(rng, soil):
    """A vineyard canvas: sky fading into `soil` colour downwards, and a random light."""
    cv = Canvas(W, H)
    grad = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
    sky = np.array([150, 170, 190])
    cv.img[:] = sky * (1 - grad) ** 2 + np.array(soil) * (1 - (1 - grad) ** 2)
    light = np.array([rng.uniform(-0.5, 0.5), -0.5, 0.8])
    return cv, light / np.linalg.norm(light)


def vineyard_scene(rng):
    cv, light = sky_and_soil(rng, [110, 90, 70])
    objects = []
    for _ in range(int(rng.integers(60, 120))):
        leaf(cv, rng, rng.uniform(0, W), rng.uniform(0, H * 0.7), rng.uniform(20, 50), 0.8)
    # trunks
    for x in np.sort(rng.uniform(80, W - 80, int(rng.integers(2, 5)))):
        width = int(rng.integers(18, 36))
        top, bottom = int(rng.uniform(H * 0.25, H * 0.45)), int(rng.uniform(H * 0.85, H))
        oid = len(objects)
        xs = x + np.cumsum(rng.normal(0, 0.6, bottom - top))
        bark = np.array([95, 70, 50]) * rng.uniform(0.7, 1.1)
        for i, yy in enumerate(range(top, bottom)):
            row = np.linspace(-1, 1, width, dtype=np.float32)
            col = bark * (0.6 + 0.4 * np.sqrt(1 - row**2))[:, None] + rng.normal(0, 8, (width, 3))
            cv.paint(yy, int(xs[i] - width / 2), np.ones((1, width), np.float32), col[None], owner=oid)
        objects.append("trunk")
    # grape bunches hanging from the cordon
    for _ in range(int(rng.integers(3, 9))):
        cx, cy = rng.uniform(50, W - 50), rng.uniform(H * 0.35, H * 0.75)
        oid = len(objects)
        if rng.uniform() < 0.5:
            grape_bunch(cv, rng, cx, cy, rng.uniform(22, 45), rng.uniform(2.2, 3.2), np.array([120, 160, 70]), oid, light)
            objects.append("tiny_grape_bunch")
        else:
            grape_bunch(cv, rng, cx, cy, rng.uniform(40, 80), rng.uniform(4.5, 6.5), np.array([140, 175, 80]), oid, light)
            objects.append("medium_grape_bunch")
    for _ in range(int(rng.integers(8, 25))):
        leaf(cv, rng, rng.uniform(0, W), rng.uniform(0, H * 0.8), rng.uniform(18, 45), 1.0)
    brightness = rng.choice([rng.uniform(0.55, 0.8), rng.uniform(0.9, 1.1), rng.uniform(1.1, 1.3)])
    return finish(cv.img, rng, brightness), cv, objects


def voc_xml(filename, w, h, boxes):
    root = ET.Element("annotation")
    ET.SubElement(root, "filename").text = filename
    size = ET.SubElement(root, "size")
    for k, v in (("width", w), ("height", h), ("depth", 3)):
        ET.SubElement(size, k).text = str(v)
    for name, (x0, y0, x1, y1), difficult in boxes:
        o = ET.SubElement(root, "object")
        ET.SubElement(o, "name").text = name
        ET.SubElement(o, "pose").text = "Unspecified"
        ET.SubElement(o, "truncated").text = "0"
        ET.SubElement(o, "difficult").text = str(int(difficult))
        b = ET.SubElement(o, "bndbox")
        for k, v in (("xmin", x0), ("ymin", y0), ("xmax", x1), ("ymax", y1)):
            ET.SubElement(b, k).text = str(int(v))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def write_tiles(out, split, scene_id, im, cv, names):
    img = np.asarray(im)
    os.makedirs(f"{out}/images/{split}", exist_ok=True)
    os.makedirs(f"{out}/annotations/{split}", exist_ok=True)
    written = []
    for ty in tile_origins(H):
        for tx in tile_origins(W):
            own = cv.owner[ty : ty + TILE, tx : tx + TILE]
            boxes = []
            for oid, name in enumerate(names):
                ys, xs = np.nonzero(own == oid)
                total = cv.area.get(oid, 0)
                if len(ys) == 0 or total == 0:
                    continue
                frac = len(ys) / total
                if frac < 0.1 or len(ys) < 30:
                    continue
                boxes.append((name, (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1), frac < 0.4))
            if not boxes and split != "test":
                continue
            stem_ = f"s{scene_id:04d}_y{ty:03d}_x{tx:04d}"
            Image.fromarray(img[ty : ty + TILE, tx : tx + TILE]).save(f"{out}/images/{split}/{stem_}.png")
            with open(f"{out}/annotations/{split}/{stem_}.xml", "w") as f:
                f.write(voc_xml(stem_ + ".png", TILE, TILE, boxes))
            written.append(stem_)
    return written


def detection_set(out, scene_fn, n_scenes, rng, calib=64):
    splits = ["train"] * int(n_scenes * 0.7) + ["val"] * int(n_scenes * 0.15)
    splits += ["test"] * (n_scenes - len(splits))
    train_tiles = []
    for i, split in enumerate(splits):
        im, cv, names = scene_fn(rng)
        tiles = write_tiles(out, split, i, im, cv, names)
        if split == "train":
            train_tiles += tiles
    pick = sorted(rng.choice(len(train_tiles), size=min(calib, len(train_tiles)), replace=False))
    with open(f"{out}/calib.txt", "w") as f:
        f.writelines(f"{train_tiles[i]}\n" for i in pick)


RED_LEAF = -2  # owner of the red (autumn) leaves in the RG2C scenes


def red_leaf(canvas, rng, cx, cy, size, shade):
    """A vine leaf of a red variety turning in autumn: the grapes' hue, flat-shaded."""
    rx, ry = size, size * rng.uniform(0.35, 0.6)
    mask, u, v, nz, r = ellipse_mask(rx, ry, rng.uniform(0, np.pi))
    red = np.array([112, 34, 52]) * shade * rng.uniform(0.55, 1.25, 3)
    col = red * (0.65 + 0.45 * nz[..., None]) + rng.normal(0, 7, (1, 1, 3))
    canvas.paint(int(cy) - r, int(cx) - r, mask, col, owner=RED_LEAF)


def rg2c_scene(rng):
    """A red-grape vineyard slope in autumn (RG2C): green and reddening leaves, trunks,
    grape bunches of red to blue-black berries, dark soil clods, soft shadows, more sensor
    noise and blur than the detection sets."""
    cv, light = sky_and_soil(rng, [95, 70, 62])
    for _ in range(int(rng.integers(40, 90))):  # soil clods: dark, round, matt
        r = rng.uniform(3, 9)
        mask, u, v, nz, rr = ellipse_mask(r, r * rng.uniform(0.6, 1.0), rng.uniform(0, np.pi))
        col = shaded(np.array([70, 40, 45]) * rng.uniform(0.6, 1.2), 0, 0.0, u, v, nz, light, rng, specular=False)
        cv.paint(int(rng.uniform(H * 0.6, H)) - rr, int(rng.uniform(0, W)) - rr, mask, col)
    red_share = rng.uniform(0.3, 0.7)
    for _ in range(int(rng.integers(70, 130))):
        paint = red_leaf if rng.uniform() < red_share else leaf
        paint(cv, rng, rng.uniform(0, W), rng.uniform(0, H * 0.75), rng.uniform(16, 50), 0.8)
    for x in np.sort(rng.uniform(80, W - 80, int(rng.integers(2, 5)))):
        width = int(rng.integers(18, 36))
        top, bottom = int(rng.uniform(H * 0.25, H * 0.45)), int(rng.uniform(H * 0.85, H))
        xs = x + np.cumsum(rng.normal(0, 0.6, bottom - top))
        bark = np.array([95, 70, 50]) * rng.uniform(0.7, 1.1)
        for i, yy in enumerate(range(top, bottom)):
            row = np.linspace(-1, 1, width, dtype=np.float32)
            col = bark * (0.6 + 0.4 * np.sqrt(1 - row**2))[:, None] + rng.normal(0, 8, (width, 3))
            cv.paint(yy, int(xs[i] - width / 2), np.ones((1, width), np.float32), col[None])
    names = []
    for _ in range(int(rng.integers(8, 16))):
        cx, cy = rng.uniform(50, W - 50), rng.uniform(H * 0.3, H * 0.75)
        ripe = rng.uniform()  # 0: red, 1: blue-black
        colour = np.array([112, 30, 58]) * (1 - ripe) + np.array([48, 30, 62]) * ripe
        grape_bunch(cv, rng, cx, cy, rng.uniform(45, 110), rng.uniform(2.8, 6), colour * rng.uniform(0.8, 1.2, 3),
                    len(names), light)
        names.append("grape")
    for _ in range(int(rng.integers(10, 30))):
        paint = red_leaf if rng.uniform() < red_share else leaf
        paint(cv, rng, rng.uniform(0, W), rng.uniform(0, H * 0.8), rng.uniform(16, 45), 1.0)
    img = cv.img
    for _ in range(int(rng.integers(2, 6))):  # soft shadows of the canopy
        sx, sy = rng.uniform(0, W), rng.uniform(0, H)
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        d = ((xx - sx) / rng.uniform(80, 300)) ** 2 + ((yy - sy) / rng.uniform(60, 200)) ** 2
        img = img * (1 - rng.uniform(0.3, 0.6) * np.exp(-d))[..., None]
    brightness = rng.choice([rng.uniform(0.45, 0.75), rng.uniform(0.85, 1.1), rng.uniform(1.1, 1.3)])
    im = finish(img + rng.normal(0, rng.uniform(4, 14), img.shape), rng, brightness)
    return im.filter(ImageFilter.GaussianBlur(rng.uniform(0.4, 1.8))), cv, names


def rg2c_set(out, n_scenes, rng):
    """Chunks with at least 10 % of grape pixels are ``grape``; chunks with at most 1 % are
    ``no_grape``, kept with a probability that favours the hard ones (red leaves or a
    bunch's edge in view) and keeps the classes near balance; the rest are left out."""
    counts = {}
    for i in range(n_scenes):
        split = "train" if i < n_scenes * 0.7 else ("val" if i < n_scenes * 0.85 else "test")
        im, cv, names = rg2c_scene(rng)
        img = np.asarray(im)
        is_grape = cv.owner >= 0
        is_red_leaf = cv.owner == RED_LEAF
        for y in range(0, H - 31, 32):
            for x in range(0, W - 31, 32):
                frac = is_grape[y : y + 32, x : x + 32].mean()
                hard = frac > 0 or is_red_leaf[y : y + 32, x : x + 32].mean() >= 0.15
                if frac >= 0.1:
                    label = "grape"
                elif frac <= 0.01 and rng.uniform() < (0.3 if hard else 0.03):
                    label = "no_grape"
                else:
                    continue
                d = f"{out}/{split}/{label}"
                os.makedirs(d, exist_ok=True)
                Image.fromarray(img[y : y + 32, x : x + 32]).save(f"{d}/s{i:04d}_y{y:03d}_x{x:04d}.png")
                counts[(split, label)] = counts.get((split, label), 0) + 1
    return counts


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="models/.cache/data")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0, help="multiplies the number of scenes")
    ap.add_argument("--only", choices=["tomato", "vineyard", "rg2c"], action="append",
                    help="generate only these sets (repeatable; the same data as a full run for rg2c, "
                    "which has its own random stream; tomato and vineyard share one)")
    a = ap.parse_args()
    only = set(a.only or ["tomato", "vineyard", "rg2c"])
    rng = np.random.default_rng(a.seed)
    if only & {"tomato", "vineyard"}:
        detection_set(f"{a.out}/tomato", tomato_scene, int(80 * a.scale), rng)
    if "vineyard" in only:
        detection_set(f"{a.out}/vineyard", vineyard_scene, int(60 * a.scale), rng)
    if "rg2c" in only:
        if os.path.isdir(f"{a.out}/rg2c"):
            shutil.rmtree(f"{a.out}/rg2c")
        counts = rg2c_set(f"{a.out}/rg2c", int(40 * a.scale), np.random.default_rng([a.seed, 2]))
        print("rg2c chunks:", dict(sorted(counts.items())))


if __name__ == "__main__":
    main()
