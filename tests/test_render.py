"""drape render: numpy z-buffer splatting to PNG (Pillow), from files of every accepted kind.

The synthetic body: a torso cylinder, a head sphere and ONE arm, on the body's left (+x in the
template's axes: +z up, -y front), so a mirrored view would show it on the wrong side.
"""

from __future__ import annotations

import numpy as np
import pytest

from drape.cli import main
from drape.render import CAPTION_PX, fit_extent, load_cloud, normal_colours, splat, view_basis

SIZE = 96


def _body(n: int = 12000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, outward unit normals, labels (torso 1, head 0, arm 2) of the synthetic body (metres)."""
    rng = np.random.default_rng(seed)
    parts = []
    # torso: cylinder radius 0.15 around z, from z = 0 to 0.9
    t = rng.uniform(0, 2 * np.pi, n // 2)
    z = rng.uniform(0.0, 0.9, n // 2)
    nrm = np.stack([np.cos(t), np.sin(t), 0 * t], 1)
    parts.append((np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), z], 1), nrm, np.ones(n // 2, int)))
    # head: sphere radius 0.1 at z = 1.05
    u = rng.normal(size=(n // 4, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    parts.append((u * 0.1 + [0, 0, 1.05], u, np.zeros(n // 4, int)))
    # the left arm only: a thin horizontal cylinder along +x from x = 0.15 to 0.55 at z = 0.8
    m = n - n // 2 - n // 4
    t = rng.uniform(0, 2 * np.pi, m)
    x = rng.uniform(0.15, 0.55, m)
    nrm = np.stack([0 * t, np.cos(t), np.sin(t)], 1)
    parts.append((np.stack([x, 0.04 * np.cos(t), 0.8 + 0.04 * np.sin(t)], 1), nrm, np.full(m, 2)))
    p, nn, lab = (np.concatenate(a) for a in zip(*parts))
    return p, nn, lab


def _panels(path, rows: int = 2, cols: int = 1) -> list[list[np.ndarray]]:
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB")).astype(np.int16)
    assert img.shape == (rows * (SIZE + CAPTION_PX), cols * SIZE, 3)
    return [[img[r * (SIZE + CAPTION_PX) + CAPTION_PX:(r + 1) * (SIZE + CAPTION_PX), c * SIZE:(c + 1) * SIZE]
             for c in range(cols)] for r in range(rows)]


def _mask(panel: np.ndarray) -> np.ndarray:
    return (np.abs(panel - 255) > 10).any(axis=2)


def test_render_npy_has_the_body_silhouette_front_and_back(tmp_path):
    p, n, lab = _body()
    src = tmp_path / "body.npy"
    np.save(src, np.concatenate([p, n, lab[:, None]], 1).astype(np.float32))  # the service's (N, 7) layout
    out = tmp_path / "body.png"
    assert main(["render", str(src), "--out", str(out), "--size", str(SIZE), "--point-size", "1"]) == 0
    (front,), (back,) = _panels(out)
    fm, bm = _mask(front), _mask(back)

    # the silhouette: where the projected body is, and nothing else
    ext = fit_extent(p, view_basis())
    x0, x1, y0, y1 = ext
    col = lambda x: int(round((x - x0) / (x1 - x0) * (SIZE - 1)))  # noqa: E731
    row = lambda z: int(round((y1 - z) / (y1 - y0) * (SIZE - 1)))  # noqa: E731
    torso = fm[row(0.6):row(0.2), col(-0.12):col(0.12)]
    assert torso.mean() > 0.97  # solid, no holes at this density and splat size
    assert not fm[row(0.6):row(0.2), col(-0.45):col(-0.25)].any()  # nothing at the body's right (no arm there)
    assert fm[row(0.83):row(0.77), col(0.3):col(0.5)].mean() > 0.8  # ...the arm, on the image's right
    top = row(1.15)  # the top of the head
    assert top >= 2 and fm[top:top + 3].any() and not fm[:top - 1].any()  # nothing above it
    # the back view is the front turned about the up axis: the same silhouette, left and right swapped
    assert (bm == fm[:, ::-1]).mean() > 0.98
    assert bm[row(0.83):row(0.77), SIZE - 1 - col(0.5):SIZE - 1 - col(0.3)].mean() > 0.8  # arm on the left now

    # z-buffer: the front view shows the front (normal -y: n*127.5+128 = (128, 0.5, 128)), the back the back
    r, cf, cb = row(0.5), col(0), SIZE - 1 - col(0)  # the torso's axis, in each view
    np.testing.assert_allclose(front[r - 2:r + 3, cf - 2:cf + 3].reshape(-1, 3).mean(0), [128, 1, 128], atol=12)
    np.testing.assert_allclose(back[r - 2:r + 3, cb - 2:cb + 3].reshape(-1, 3).mean(0), [128, 255, 128], atol=12)


def test_splat_nearest_wins_whatever_the_order():
    b = view_basis()
    pts = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])  # nearest to the front camera: index 1
    col = np.eye(3)
    for perm in ([0, 1, 2], [1, 0, 2], [2, 1, 0], [2, 0, 1]):
        img = splat(pts[perm], col[perm], b, size=5, extent=(-1, 1, -1, 1), radius=1)
        np.testing.assert_array_equal(img[2, 2], col[1])
        np.testing.assert_array_equal(img[1, 2], col[1])  # the disk, too
        np.testing.assert_array_equal(img[0, 0], [1, 1, 1])  # background outside it
    assert normal_colours(np.array([[0.0, -1.0, 0.0]]))[0] * 255 == pytest.approx([128, 0.5, 128])


def test_render_ply_and_dataset_frame_side_by_side(tmp_path):
    from service.formats import encode_ply

    p, n, lab = _body(4000)
    ply = tmp_path / "pred.ply"
    ply.write_bytes(encode_ply(p.astype(np.float32), n.astype(np.float32), lab.astype(np.uint8)))
    c = load_cloud(ply)
    np.testing.assert_allclose(c.points, p, atol=1e-6)
    np.testing.assert_allclose(c.normals, n, atol=1e-6)
    np.testing.assert_array_equal(c.labels, lab)
    frame = tmp_path / "frame.npz"  # a dataset frame: ReSynth keys
    np.savez(frame, scan_pc=(p * [1, 1, 0.9]).astype(np.float32), scan_n=n.astype(np.float32),
             body_verts=p[:100].astype(np.float32))
    out = tmp_path / "pair.png"
    assert main(["render", str(ply), "--gt", str(frame), "--out", str(out), "--size", str(SIZE)]) == 0
    (pred_f, gt_f), (pred_b, gt_b) = _panels(out, cols=2)
    for m in (pred_f, gt_f, pred_b, gt_b):
        assert 0.05 < _mask(m).mean() < 0.6
    # one screen window for both columns: the GT (scaled to 0.9 in height) is shorter than the prediction
    rows = lambda m: np.flatnonzero(_mask(m).any(axis=1))  # noqa: E731
    assert rows(gt_f)[0] > rows(pred_f)[0] + 3 and abs(rows(gt_f)[-1] - rows(pred_f)[-1]) <= 1

    # label colours; a single view
    out = tmp_path / "labels.png"
    assert main(["render", str(frame.with_name("pred.ply")), "--colour", "label", "--views", "front", "--out", str(out),
                 "--size", str(SIZE)]) == 0
    ((lf,),) = _panels(out, rows=1)
    assert (np.abs(lf - [237, 115, 41]) < 3).all(axis=2).sum() > 30  # the arm's generated label


def test_render_refuses_bad_input(tmp_path, capsys):
    bad = tmp_path / "x.npy"
    np.save(bad, np.zeros((10, 4), np.float32))
    assert main(["render", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert "(N, 3), (N, 6) or (N, 7)" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "none.npz"), "--out", str(tmp_path / "x.png")]) == 2
    assert main(["render", str(bad), "--views", "side", "--out", str(tmp_path / "x.png")]) == 2


def test_label_colours_from_a_palette():
    """Patch ids coloured from PATCH_COLOURS; labels beyond a palette take its last colour."""
    from drape.render import LABEL_COLOURS, PATCH_COLOURS, label_colours

    np.testing.assert_array_equal(label_colours(np.array([0, 7, 9]), PATCH_COLOURS),
                                  PATCH_COLOURS[[0, 7, 7]])
    np.testing.assert_array_equal(label_colours(np.array([2])), LABEL_COLOURS[[2]])
