"""ModelNet on tiny h5 trees (real ModelNet40 meshes sampled to 2048 points), the RPM-Net/Predator
crop protocol against a transcription of the reference's legacy-RNG pipeline, and bad input."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from oaaformer.data import ModelNet
from oaaformer.data.modelnet import modelnet_sample

h5py = pytest.importorskip("h5py", reason="h5py is needed to write the test h5 files")


def read_off(path):
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    head = lines[0].strip()
    if head == "OFF":
        counts, body = lines[1], lines[2:]
    else:  # "OFF<nv> <nf> <ne>" on one line (a ModelNet quirk)
        counts, body = head[3:], lines[1:]
    nv, nf = (int(x) for x in counts.split()[:2])
    V = np.array([[float(x) for x in ln.split()[:3]] for ln in body[:nv]])
    F = np.array([[int(x) for x in ln.split()[1:4]] for ln in body[nv : nv + nf]])
    return V, F


def sample_mesh(V, F, n, rng):
    """Area-weighted surface samples, centred and scaled into the unit sphere (as the h5 files)."""
    a, b = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    area = np.linalg.norm(np.cross(a, b), axis=1)
    f = rng.choice(len(F), n, p=area / area.sum())
    u = rng.random((n, 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    X = V[F[f, 0]] + u[:, :1] * a[f] + u[:, 1:] * b[f]
    X -= X.mean(0)
    return (X / np.linalg.norm(X, axis=1).max()).astype(np.float32)


def make_modelnet_tree(shared, root, drop_key=None):
    """shape_names.txt (the real 40 names), {train,test}_files.txt, ply_data_{train0,test0,test1}.h5."""
    root.mkdir(parents=True)
    names = (shared / "modelnet/metadata/predator/modelnet40_all.txt").read_text().split()
    (root / "shape_names.txt").write_text("\n".join(names) + "\n")
    meshes = [read_off(p) for p in sorted((shared / "modelnet/meshes").glob("*.off"))]
    rng = np.random.default_rng(0)
    files = {"train": ["ply_data_train0.h5"], "test": ["ply_data_test0.h5", "ply_data_test1.h5"]}
    content = {}
    for subset, fnames in files.items():
        for fname in fnames:
            n = 10
            data = np.stack([sample_mesh(*meshes[k % len(meshes)], 2048, rng) for k in range(n)])
            labels = rng.integers(0, 40, (n, 1)).astype(np.uint8)
            content[fname] = (data, labels)
            with h5py.File(root / fname, "w") as f:
                if drop_key != "data":
                    f["data"] = data
                f["normal"] = np.zeros_like(data)
                if drop_key != "label":
                    f["label"] = labels
        (root / f"{subset}_files.txt").write_text("".join(f"data/modelnet40_ply_hdf5_2048/{fn}\n" for fn in fnames))
    return names, content, files


def reference_pipeline(raw, idx, p_keep, num_points=717):
    """A transcription of the reference transforms (RegTR's modelnet_transforms, crop protocol) on
    the *global* legacy numpy RNG, to check the draw order and reseeding."""
    state = np.random.get_state()
    try:
        p = np.array([p_keep], dtype=np.float32)[0]

        def sphere():
            phi = np.random.uniform(0.0, 2 * np.pi)
            cos_theta = np.random.uniform(-1.0, 1.0)
            th = np.arccos(cos_theta)
            return np.stack((np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)), axis=-1)

        def crop(points):
            d = np.dot(points - np.mean(points, axis=0), sphere())
            return points[d > 0] if p == 0.5 else points[d > np.percentile(d, (1.0 - p) * 100)]

        np.random.seed(idx)
        src, ref = crop(raw.copy()), crop(raw.copy())
        np.random.seed(idx)
        angles = [np.random.uniform() * np.pi * 45.0 / 180.0 for _ in range(3)]
        cx, cy, cz = np.cos(angles)
        sx, sy, sz = np.sin(angles)
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        t = np.random.uniform(-0.5, 0.5, 3)
        g = np.concatenate((Rx @ Ry @ Rz, t[:, None]), axis=1).astype(np.float32)
        src = np.einsum("ij,bj->bi", g[:, :3], src) + g[:, 3:4].T
        gt = np.concatenate([g[:, :3].T, -g[:, :3].T @ g[:, 3:4]], axis=1)
        np.random.seed(idx)
        src = src[np.random.choice(src.shape[0], num_points, replace=False)]
        ref = ref[np.random.choice(ref.shape[0], num_points, replace=False)]
        for pts in (src, ref):
            pts[:, :3] += np.clip(np.random.normal(0.0, scale=0.01, size=(pts.shape[0], 3)), -0.05, 0.05)
        ref = ref[np.random.permutation(ref.shape[0])]
        src = src[np.random.permutation(src.shape[0])]
        return src, ref, gt
    finally:
        np.random.set_state(state)


@pytest.fixture
def mn_tree(shared_data, tmp_path):
    return (tmp_path / "modelnet40_ply_hdf5_2048",) + make_modelnet_tree(
        shared_data, tmp_path / "modelnet40_ply_hdf5_2048"
    )


def test_category_split(shared_data, mn_tree):
    root, names, content, files = mn_tree
    half1 = (shared_data / "modelnet/metadata/predator/modelnet40_half1.txt").read_text().split()
    half2 = (shared_data / "modelnet/metadata/predator/modelnet40_half2.txt").read_text().split()
    for split, subset, half in (("train", "train", half1), ("val", "test", half1), ("test", "test", half2)):
        ds = ModelNet(root, split)
        assert ds.categories == half
        keep = [names.index(c) for c in half]
        expected = np.concatenate([content[f][0][np.isin(content[f][1][:, 0], keep)] for f in files[subset]])
        assert len(ds) == len(expected) > 0
        np.testing.assert_array_equal(ds.data, expected)  # file order, then order within the file
        assert all(ds[k]["category"] in half for k in range(len(ds)))


@pytest.mark.parametrize("overlap,p_keep", [("normal", 0.7), ("lo", 0.5)])
def test_deterministic_protocol_matches_reference(mn_tree, overlap, p_keep):
    root = mn_tree[0]
    ds = ModelNet(root, "test", overlap=overlap)
    assert ds.p_keep == p_keep and ds.deterministic
    for idx in range(len(ds)):
        item = ds[idx]
        src, ref, gt = reference_pipeline(ds.data[idx], idx, p_keep)
        np.testing.assert_array_equal(item["src_points"], src)
        np.testing.assert_array_equal(item["ref_points"], ref)
        np.testing.assert_array_equal(item["transform"][:3], gt.astype(np.float64))
        np.testing.assert_array_equal(item["raw_points"], ds.data[idx])
        assert item["index"] == idx
    again = ModelNet(root, "test", overlap=overlap)[1]
    np.testing.assert_array_equal(again["src_points"], ds[1]["src_points"])


def test_geometry_and_overlap_range(mn_tree):
    root = mn_tree[0]
    for overlap, lo, hi in (("normal", 0.66, 0.76), ("lo", 0.45, 0.56)):
        ds = ModelNet(root, "test", overlap=overlap)
        for idx in range(len(ds)):
            it = ds[idx]
            assert it["src_points"].shape == it["ref_points"].shape == (717, 3)
            T = it["transform"]
            R = T[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
            angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            assert angle <= 45 * np.sqrt(3) + 1e-3 and np.abs(T[:3, 3]).max() < 0.5 * 3
            tree = cKDTree(it["raw_points"])
            # ref is X cropped + jitter (|noise| <= 0.05 per axis); T maps src back onto X as well
            assert tree.query(it["ref_points"])[0].max() <= 0.05 * np.sqrt(3) + 1e-6
            moved = it["src_points"] @ R.T + T[:3, 3]
            assert tree.query(moved)[0].max() <= 0.05 * np.sqrt(3) + 1e-4
            assert 0 < it["overlap"] <= 1
        # mean crop overlap (fraction of the cropped source kept by the reference crop) over 400
        # deterministic samples of one real model: ~0.71 (p_keep 0.7) and ~0.50 (p_keep 0.5)
        ovs = [modelnet_sample(ds.data[0], ds.p_keep, index=i)["overlap"] for i in range(400)]
        assert lo < np.mean(ovs) < hi, (overlap, np.mean(ovs))


def test_train_split_random_stream(mn_tree):
    ds = ModelNet(mn_tree[0], "train")
    assert not ds.deterministic and ds.p_keep == 0.7
    a, b = ds[0], ds[0]
    assert a["src_points"].shape == (717, 3)
    assert not np.array_equal(a["src_points"], b["src_points"])


def test_bad_inputs(shared_data, tmp_path):
    with pytest.raises(FileNotFoundError, match="expected the modelnet40_ply_hdf5_2048 folder .*nowhere"):
        ModelNet(tmp_path / "nowhere", "train")
    root = tmp_path / "nolabel"
    make_modelnet_tree(shared_data, root, drop_key="label")
    with pytest.raises(
        ValueError,
        match=r"ply_data_train0.h5: expected h5 datasets 'data' \(B,N,3\) and 'label' "
        r"\(B,1\), missing \['label'\]",
    ):
        ModelNet(root, "train")
    root = tmp_path / "ok"
    make_modelnet_tree(shared_data, root)
    (root / "ply_data_test1.h5").unlink()
    with pytest.raises(FileNotFoundError, match=r"expected the h5 file .*ply_data_test1.h5"):
        ModelNet(root, "test")
    (root / "ply_data_test1.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match=r"ply_data_test1.h5 is not a readable HDF5 file"):
        ModelNet(root, "test")
    (root / "shape_names.txt").unlink()
    with pytest.raises(FileNotFoundError, match="expected the category list shape_names.txt"):
        ModelNet(root, "train")
    with pytest.raises(ValueError, match="overlap expected one of"):
        ModelNet(root, "train", overlap="high")


def test_collate_of_two_pairs_feeds_the_network(mn_tree):
    """ModelNet items -> collate (B = 2) -> the tiny OAAFormer in eval mode."""
    import torch

    import oaaformer
    from oaaformer.config import load_config
    from oaaformer.data import collate

    cfg = load_config("tiny", "backbone.neighbor_limits=[12,22,32]")
    ds = ModelNet(mn_tree[0], "test")
    batch = collate([ds[0], ds[1]], cfg)
    assert batch["lengths"][0].tolist() == [717, 717, 717, 717]
    torch.manual_seed(0)
    model = oaaformer.build_model(cfg).eval()
    with torch.no_grad():
        out = model(batch)
    assert out["transform"].shape == (2, 4, 4) and len(out["pairs"]) == 2
    for k, pair in enumerate(out["pairs"]):
        assert torch.isfinite(pair["transform"]).all()
        n_ref_c = int(batch["lengths"][-1][k])
        n_src_c = int(batch["lengths"][-1][2 + k])
        assert pair["ref_points_c"].shape == (n_ref_c, 3) and pair["src_points_c"].shape == (n_src_c, 3)
        assert pair["ref_overlap"].shape == (n_ref_c,) and pair["src_overlap"].shape == (n_src_c,)
