"""Segmentations (issue 17): Slicer .seg.nrrd (names, colours, label values, two layers with overlaps), label maps
with class tables (ITK-SNAP, FreeSurfer, Slicer .ctbl, CSV, JSON, TotalSegmentator), another grid (nearest label
in world space against a brute-force search), bad input, and the import into the Structures list with the
overlap order re-resolved at render. Files are written by slicerio / pynrrd / nibabel in .venv-gen
(tests/gen/segmentations.py) from known masks and read by the extension's bundled readers."""
import importlib
import json
import os
from pathlib import Path

import bpy
import numpy as np
import pytest

from helpers import desc_from_scene, run_gen

GEN = Path(__file__).parent / "gen" / "segmentations.py"
OUTDIR = Path(__file__).resolve().parents[1] / "out" / "tests" / "segfiles"


@pytest.fixture(scope="module")
def files():
    if not (OUTDIR / "expect.json").exists() or (OUTDIR / "expect.json").stat().st_mtime < GEN.stat().st_mtime:
        run_gen(GEN, OUTDIR)
    m = np.load(OUTDIR / "masks.npz")
    return OUTDIR, {k: m[k] for k in m.files}, json.loads((OUTDIR / "expect.json").read_text())


@pytest.fixture(scope="module")
def S(fab):
    return importlib.import_module(fab.__name__ + ".addon.readers.segmentation")


@pytest.fixture(scope="module")
def scan(fab, files):
    return fab.addon.readers.read_volume(files[0] / "scan.nrrd")


def by_name(st):
    return {e["name"]: e for e in st.entries}


def mask_of(S, st, sid):
    return S.structure_mask(st.labels, st.overlap_index, st.overlap_ids, sid)


def test_seg_nrrd_names_colours_values(S, files, scan):
    d, m, ex = files
    seg = S.read_segmentation(d / "three.seg.nrrd", like=scan)
    assert [s.name for s in seg.segments] == ["Grey matter", "White matter", "Skull base"]
    assert [s.value for s in seg.segments] == [3, 5, 9]
    for s, k in zip(seg.segments, ("grey", "white", "skull")):
        np.testing.assert_allclose(s.color, ex["colors"][k], atol=1e-6)
    st = S.structures(S.resample(seg, scan), scan.array.shape)
    e = by_name(st)
    assert [e[n]["id"] for n in ("Grey matter", "White matter", "Skull base")] == [3, 5, 9]  # the file's values
    np.testing.assert_array_equal(mask_of(S, st, 3), m["grey"] & ~m["white"] & ~m["skull"])
    np.testing.assert_array_equal(mask_of(S, st, 5), m["white"])
    np.testing.assert_array_equal(mask_of(S, st, 9), m["skull"] & ~m["white"])
    assert st.overlap_index.size == 0


def test_seg_nrrd_two_layers_keep_overlaps(S, files, scan):
    d, m, _ex = files
    seg = S.read_segmentation(d / "layers.seg.nrrd", like=scan)
    assert len(seg.layers) == 2 and [s.layer for s in seg.segments] == [0, 1, 1]
    st = S.structures(S.resample(seg, scan), scan.array.shape)
    e = by_name(st)
    g, w, s = (e[n]["id"] for n in ("Grey matter", "White matter", "Skull base"))
    assert (g, w, s) == (1, 2, 3)  # values repeat across layers: 1, 2, 3 in the file's order
    for sid, k in ((g, "grey"), (w, "white"), (s, "skull")):  # every structure's voxels = its source mask
        np.testing.assert_array_equal(mask_of(S, st, sid), m[k])
        assert e[{g: "Grey matter", w: "White matter", s: "Skull base"}[sid]]["voxels"] == int(m[k].sum())
    both = (m["grey"].astype(int) + m["white"] + m["skull"]) > 1
    np.testing.assert_array_equal(np.sort(st.overlap_index), np.flatnonzero(both))
    # default: the smaller structure on top
    assert m["white"].sum() < m["grey"].sum()
    assert np.all(st.labels[m["white"]] == w)
    gs = m["grey"] & m["skull"]
    assert gs.any()
    top = s if m["skull"].sum() < m["grey"].sum() else g
    assert np.all(st.labels[gs] == top)
    assert any("more than one structure" in x for x in st.warnings)
    # the user's order: grey on top everywhere; hiding grey gives its overlaps back to the others
    rank = {g: 10, w: 1, s: 2}
    win = S.resolve(st.overlap_ids, rank)
    assert np.all(win == g)
    win = S.resolve(st.overlap_ids, rank, hidden=[g])
    lab = st.labels.copy()
    lab.ravel()[st.overlap_index] = win
    assert np.all(lab[m["white"]] == w) and np.all(lab[gs & ~m["white"]] == s)


def test_resolve_brute_force(S):
    rng = np.random.default_rng(3)
    ids = rng.integers(0, 6, size=(500, 3)).astype(np.uint16)
    rank = {i: int(rng.integers(-5, 5)) for i in range(1, 6)}
    hidden = [2, 4]
    got = S.resolve(ids, rank, hidden)
    for row, gv in zip(ids, got):
        c = [int(i) for i in row if i]
        if not c:
            assert gv == 0
            continue
        want = max(c, key=lambda i: (i not in hidden, rank[i], i))
        assert gv == want


TABLES = ("lm.itksnap.txt", "lm.fs.txt", "lm.ctbl", "lm.csv", "lm.json")


@pytest.mark.parametrize("table", TABLES)
def test_label_map_with_class_table(S, files, scan, table):
    d, m, ex = files
    seg = S.read_segmentation(d / "lm.nii.gz", like=scan, table=d / table)
    st = S.structures(S.resample(seg, scan), scan.array.shape)
    e = {x["id"]: x for x in st.entries}
    assert sorted(e) == [1, 2, 7]
    for i in (1, 2, 7):
        name, col = ex["table"][str(i)]
        assert e[i]["name"].replace("_", " ") == name
        np.testing.assert_allclose(e[i]["color"], col, atol=1e-6)
        np.testing.assert_array_equal(st.labels == i, m["lm"] == i)
    assert any("no voxels" in w and "Nothing here" in w.replace("_", " ") for w in st.warnings)


def test_label_without_table_entry_and_totalsegmentator(S, files, scan, tmp_path):
    d, m, _ex = files
    (tmp_path / "t.json").write_text(json.dumps({"1": "Grey", "2": "White"}))
    seg = S.read_segmentation(d / "lm.nii.gz", like=scan, table=tmp_path / "t.json")
    names = {s.value: s.name for s in seg.segments}
    assert names == {1: "Grey", 2: "White", 7: "Label 7"}
    assert any("no entry" in w and "7" in w for w in seg.warnings)
    seg = S.read_segmentation(d / "lm.nii.gz", like=scan, table="totalsegmentator")
    assert {s.value: s.name for s in seg.segments} == {1: "spleen", 2: "kidney_right", 7: "pancreas"}
    T = importlib.import_module(S.__name__.rsplit(".", 1)[0] + ".label_tables").builtin_table("totalsegmentator")
    assert len(T.entries) == 117 and T.entries[5][0] == "liver" and T.entries[117][0] == "costal_cartilages"


def test_many_labels_table(S, fab, scan, tmp_path):
    """150 labels with a CSV table: every one named, its voxels kept."""
    import nibabel as nib
    lab = (np.arange(scan.array.size) % 151).reshape(scan.array.shape).astype(np.int16)
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ scan.affine
    nib.save(nib.Nifti1Image(lab.transpose(2, 1, 0), ras), str(tmp_path / "many.nii.gz"))
    (tmp_path / "many.csv").write_text("".join(f"{i},organ {i},{i},{255 - i},7\n" for i in range(1, 151)))
    st = S.structures(S.resample(S.read_segmentation(tmp_path / "many.nii.gz", table=tmp_path / "many.csv"), scan))
    assert len(st.entries) == 150 and st.entries[149]["name"] == "organ 150"
    np.testing.assert_array_equal(st.labels, lab)


def test_other_grid_nearest_in_world_space(S, files, scan):
    d, _m, _ex = files
    seg = S.read_segmentation(d / "coarse.seg.nrrd")
    CA = np.load(d / "coarse_affine.npy")
    src = np.load(d / "coarse_voxels.npy")  # indexed by the file's axes (a0, a1, a2)
    np.testing.assert_allclose(seg.affine, CA, atol=1e-9)
    out = S.resample(seg, scan)
    assert any("resampled onto the scan's grid by nearest label in world space" in w for w in out.warnings)
    # brute force: every scan voxel centre takes the source voxel nearest in world space (inside its box)
    nz, ny, nx = scan.array.shape
    kk, jj, ii = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    P = (scan.affine[:3, :3] @ np.stack([ii.ravel(), jj.ravel(), kk.ravel()]) + scan.affine[:3, 3:]).T
    a = np.stack(np.meshgrid(*[np.arange(n) for n in src.shape], indexing="ij"), -1).reshape(-1, 3)
    Q = (CA[:3, :3] @ a.T + CA[:3, 3:]).T
    d2 = ((P[:, None, :] - Q[None, :, :]) ** 2).sum(-1)
    near = np.argmin(d2, axis=1)
    sp = np.linalg.norm(CA[:3, :3], axis=0)
    inside = np.all(np.abs(np.linalg.solve(CA[:3, :3], (P - Q[near]).T)) <= 0.5 + 1e-9, axis=0)
    want = np.where(inside, src.reshape(-1)[near], 0).reshape(nz, ny, nx)
    assert sp.min() > 1.9 and want.sum() > 50
    np.testing.assert_array_equal(out.layers[0], want)


def test_no_overlap_refused(S, files, scan, FabricaError):
    d, _m, _ex = files
    with pytest.raises(FabricaError, match="does not overlap the scan"):
        S.resample(S.read_segmentation(d / "far.seg.nrrd"), scan)


def test_bad_input(S, fab, files, scan, tmp_path, FabricaError):
    import nibabel as nib
    d, _m, _ex = files
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ scan.affine
    a = np.zeros(scan.array.shape[::-1], np.float32)
    a[1, 1, 1] = np.nan
    nib.save(nib.Nifti1Image(a, ras), str(tmp_path / "nan.nii"))
    with pytest.raises(FabricaError, match="nan.nii.*NaN"):
        S.read_segmentation(tmp_path / "nan.nii")
    a = np.zeros(scan.array.shape[::-1], np.int16)
    a[2, 2, 2] = -3
    nib.save(nib.Nifti1Image(a, ras), str(tmp_path / "neg.nii"))
    with pytest.raises(FabricaError, match="neg.nii.*negative"):
        S.read_segmentation(tmp_path / "neg.nii")
    nib.save(nib.Nifti1Image(np.zeros_like(a), ras), str(tmp_path / "empty.nii"))
    with pytest.raises(FabricaError, match="holds no labelled voxel"):
        S.structures(S.read_segmentation(tmp_path / "empty.nii"))
    raw = (d / "three.seg.nrrd").read_bytes()
    (tmp_path / "cut.seg.nrrd").write_bytes(raw[: len(raw) - 40])
    with pytest.raises(FabricaError, match="cut.seg.nrrd"):
        S.read_segmentation(tmp_path / "cut.seg.nrrd")
    (tmp_path / "bad.txt").write_text('1 255 0 0 1 1 1 "A"\n1 0 255 0 1 1 1 "B"\n')
    with pytest.raises(FabricaError, match="bad.txt.*appears twice"):
        S.read_segmentation(d / "lm.nii.gz", table=tmp_path / "bad.txt")
    (tmp_path / "bad.csv").write_text("id,name\nx,liver\n")
    with pytest.raises(FabricaError, match="bad.csv' line 2: the label id 'x' is not a number"):
        S.read_segmentation(d / "lm.nii.gz", table=tmp_path / "bad.csv")


def test_dicom_dispatch_by_sop_class(S, tmp_path, FabricaError):
    import pydicom
    from pydicom.dataset import FileMetaDataset
    for sop, mod in ((S.SOP_SEG, "dicom_seg"), (S.SOP_RTSTRUCT, "rtstruct"), ("1.2.840.10008.5.1.4.1.1.2", None)):
        ds = pydicom.Dataset()
        ds.SOPClassUID = sop
        ds.SOPInstanceUID = pydicom.uid.generate_uid()
        ds.file_meta = FileMetaDataset()
        ds.file_meta.MediaStorageSOPClassUID = sop
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.file_meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
        p = tmp_path / f"{sop}.dcm"
        ds.save_as(str(p), enforce_file_format=True)
        if mod is None:
            with pytest.raises(FabricaError, match="not a segmentation"):
                S.read_segmentation(p)
            continue
        assert S.detect_segmentation(p) == ("dicom-seg" if mod == "dicom_seg" else "rtstruct")
        if importlib.util.find_spec(S.__name__.rsplit(".", 1)[0] + "." + mod) is None:
            with pytest.raises(FabricaError, match="not supported yet"):
                S.read_segmentation(p)


def _import(fab, files, seg, **kw):
    d = files[0]
    return fab.addon.importer.import_volume(bpy.context, str(d / "scan.nrrd"), labels_path=str(d / seg),
                                            directory=str(kw.pop("directory")), **kw)


def test_import_fills_structures_and_resolves_order(fab, files, tmp_path):

    d, m, ex = files
    obj, warnings = _import(fab, files, "layers.seg.nrrd", directory=tmp_path)
    fs = obj.data.fabrica
    got = {lab.name: lab for lab in fs.labels}
    assert sorted(got) == sorted(ex["names"].values())
    for k, n in ex["names"].items():
        # the file's display sRGB, linearised (IEC 61966-2-1) into the default Linear Rec.709 working space
        c = np.asarray(ex["colors"][k], float)
        want = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        np.testing.assert_allclose(tuple(got[n].color), want, atol=1e-6)
        assert got[n].use_color and got[n].voxels == int(m[k].sum())
    assert got["White matter"].priority > got["Grey matter"].priority
    assert any("more than one structure" in w for w in warnings)
    assert os.path.isfile(fab.addon.importer.segments_file(fab.addon.readback.vdb_path(obj.data)))
    g, w = got["Grey matter"].label_id, got["White matter"].label_id
    X = importlib.import_module(fab.__name__ + ".addon.effects.clip.extrude")  # the cut / extrude header text's name
    assert X.structure_name(fs, w) == "White matter"
    # a lit sphere for the structure picked in the list (the Structures panel's button)
    assert bpy.ops.fabrica.finish_sphere_add(label_id=w) == {"FINISHED"}
    assert bpy.ops.fabrica.finish_sphere_add(label_id=w) == {"FINISHED"}  # again: selects it, no second row
    sph = bpy.context.scene.fabrica.finish.spheres
    assert [x.label_id for x in sph] == [w]
    fab.addon.importer.frame_camera(bpy.context, obj)
    item = desc_from_scene(fab).volumes[0]
    assert np.all(item.labels[m["white"]] == w)  # as imported: no copy, the file's labels
    got["Grey matter"].priority = 100  # grey on top: the render's label volume changes at the overlaps only
    item2 = desc_from_scene(fab).volumes[0]
    assert np.all(item2.labels[m["grey"]] == g)
    np.testing.assert_array_equal(item2.labels[~m["grey"]], item.labels[~m["grey"]])
    assert item2.labels_key != item.labels_key
    got["Grey matter"].visible = False  # hidden grey gives way
    item3 = desc_from_scene(fab).volumes[0]
    assert np.all(item3.labels[m["white"]] == w)
    # a re-import of the same source reuses the cache and still names the structures
    obj2, _ = _import(fab, files, "layers.seg.nrrd", directory=tmp_path)
    assert sorted(lab.name for lab in obj2.data.fabrica.labels) == sorted(ex["names"].values())


def test_import_bad_segmentation_leaves_nothing(fab, files, tmp_path, FabricaError):
    before = (len(bpy.data.objects), len(bpy.data.volumes), len(bpy.data.materials))
    with pytest.raises(FabricaError, match="does not overlap"):
        _import(fab, files, "far.seg.nrrd", directory=tmp_path)
    assert (len(bpy.data.objects), len(bpy.data.volumes), len(bpy.data.materials)) == before
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".vdb", ".npz"))]


def _exr_attribs(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    sp = inp.spec()
    out = {a.name: a.value for a in sp.extra_attribs}
    inp.close()
    return out


def test_overlaps_in_every_label_reader_gpu(fab, files, tmp_out):
    """The layered .seg.nrrd imported, own colours on, lit spheres per structure (the finish) and the Structure
    pass: GPU == reference for the import's order and for grey moved on top; the Structure pass where the skull
    overlaps grey's rim names the skull first (the smaller), then grey; the names reach the
    render's metadata (EXR header)."""
    from helpers import compare_covered, render, setup_render
    R = fab.addon.render
    d, m, ex = files
    obj, _ = _import(fab, files, "layers.seg.nrrd", directory=tmp_out, scale=0.01)
    from helpers import set_ramp
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.15, (1, 1, 1, 0.0)), (0.25, (1, 1, 1, 0.5)), (1.0, (1, 1, 1, 1.0))],
             (0.0, 420.0))
    fab.addon.importer.frame_camera(bpy.context, obj, direction=(0.2, 0.3, 1.0), distance=1.5)
    setup_render(40, 40, spv=1.0)
    sc = bpy.context.scene
    sc.view_layers[0].use_pass_normal = True
    fin = sc.fabrica.finish
    fin.enabled = True
    for lab in obj.data.fabrica.labels:
        fin.spheres.add().label_id = lab.label_id
    bpy.context.view_layer.update()
    labs = {lab.name: lab for lab in obj.data.fabrica.labels}
    g, w = labs["Grey matter"].label_id, labs["White matter"].label_id
    pics = []
    for order in ("import", "grey on top"):
        if order == "grey on top":
            labs["Grey matter"].priority = 1000
            bpy.context.view_layer.update()
        rgba, _depth = render(str(tmp_out / f"seg_{order.replace(' ', '_')}.png"))
        desc = desc_from_scene(fab)
        compare_covered(fab, rgba, desc, min_cover=0.1, mean=4e-3, mx=0.08, label=order)
        fr = R.reference.render_frame(desc)
        want = R.maps.passes_from_map(fr.extra["normal"])["Structure"]
        got = fab.api.last_render()["Structure"]
        assert np.mean(got != want) < 0.02, order
        pics.append((rgba, got))
        names = fab.api.last_render()["structure_names"][obj.name]
        assert names[g] == "Grey matter" and names[w] == "White matter"
    # the skull overlaps grey's rim: skull (the smaller) on top at import, grey once moved on top
    sk = labs["Skull base"].label_id
    assert labs["Skull base"].voxels < labs["Grey matter"].voxels
    assert (pics[0][1] == sk).sum() > 20 and (pics[1][1] == g).sum() > (pics[0][1] == g).sum() + 5
    assert np.abs(pics[0][0] - pics[1][0]).max() > 0.05  # the order shows
    meta = _exr_attribs(tmp_out / "seg_grey_on_top.exr")
    key = next((k for k in meta if "Fabrica Structures" in k), None)
    assert key is not None, sorted(meta)
    assert f"{g}=Grey matter" in str(meta[key]) and f"{w}=White matter" in str(meta[key])


def test_clip_reads_the_resolved_overlaps(fab, files, tmp_out):
    """A cut through the layered segmentation with white matter (inside grey: every white voxel is an overlap)
    extruded 40 mm: as imported (white on top) the extrusion draws white matter on the cut-away side; with grey
    moved on top white has no voxel left in the resolved labels, so the extrusion draws nothing of it. GPU ==
    reference (which reads the resolved labels) in both orders."""
    from helpers import compare_covered, gpu_frame, set_ramp, setup_render
    from xs_helpers import cut, extrude
    obj, _ = _import(fab, files, "layers.seg.nrrd", directory=tmp_out, scale=0.01)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.15, (1, 1, 1, 0.0)), (0.25, (1, 1, 1, 0.6)), (1.0, (1, 1, 1, 1.0))],
             (0.0, 420.0))
    fab.addon.importer.frame_camera(bpy.context, obj, direction=(0.3, 1.0, -0.3), distance=1.6)
    setup_render(40, 40, spv=1.0)
    labs = {lab.name: lab for lab in obj.data.fabrica.labels}
    w = labs["White matter"].label_id
    va = fab.addon.readback.read_cached(fab.addon.readback.vdb_path(obj.data))
    c = np.array(obj.matrix_world) @ va.grid_affine @ np.array([*(np.array(va.array.shape[::-1]) / 2 - 0.5), 1.0])
    cut(obj, c[:3], normal=(0.0, -1.0, 0.0))
    plain, _ = gpu_frame(fab, desc_from_scene(fab))
    extrude(obj, w, 1, 40.0)
    out = []
    for order in ("import", "grey on top"):
        if order == "grey on top":
            labs["Grey matter"].priority = 1000
            bpy.context.view_layer.update()
        desc = desc_from_scene(fab)
        rgba, _ = gpu_frame(fab, desc)
        compare_covered(fab, rgba, desc, min_cover=0.1, mean=1e-4, mx=3e-3, label=f"clip {order}")
        assert int((desc.volumes[0].labels == w).sum()) == (int(files[1]["white"].sum()) if order == "import" else 0)
        out.append(rgba)
    assert np.abs(out[0] - plain).max() > 0.05  # white matter pulled out of the cut
    assert np.abs(out[1] - out[0]).max() > 0.05  # under grey, white has no voxel left to pull out


def test_import_totalsegmentator_table_and_cache_cleaning(fab, files, tmp_path):
    """A label map imported with the built-in TotalSegmentator table: its class names, palette colours, own colour
    on; the segments file goes with its .vdb when the cache is cleaned (the volume deleted)."""
    d, m, _ex = files
    obj, warnings = fab.addon.importer.import_volume(bpy.context, str(d / "scan.nrrd"),
                                                     labels_path=str(d / "lm.nii.gz"), labels_table="totalsegmentator")
    labs = {lab.label_id: lab for lab in obj.data.fabrica.labels}
    assert {i: lab.name for i, lab in labs.items()} == {1: "spleen", 2: "kidney_right", 7: "pancreas"}
    assert all(lab.use_color for lab in labs.values())
    np.testing.assert_allclose(tuple(labs[7].color), fab.addon.importer.palette(7), atol=1e-6)
    assert any("114 class-table entries have no voxels" in w for w in warnings)
    vdb = fab.addon.readback.vdb_path(obj.data)
    side = fab.addon.importer.segments_file(vdb)
    assert os.path.isfile(side)
    assert fab.addon.caches._owner_vdb(os.path.basename(side)) == os.path.basename(vdb)
    bpy.data.objects.remove(obj)
    bpy.data.volumes.remove(bpy.data.volumes[0])
    fab.addon.caches.clean("SESSION")  # this session's files nothing uses any more
    assert not os.path.exists(vdb) and not os.path.exists(side)
