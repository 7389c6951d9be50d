"""Compressed DICOM transfer syntaxes (issue 19 A): each syntax from one classic CT series, imported by the
extension's bundled decoders in a test process that holds only what a user's Blender holds (conftest), equals
the uncompressed series voxel for voxel and in geometry; the lossy ones stay within their stated error and match
an independent decoder (run in .venv-gen); damaged frames and undecodable syntaxes are refused with the file, the
frame and the reason, leaving nothing behind."""
import glob
import hashlib
import json
import os
import threading

import numpy as np
import pytest

from conftest import OUT, ROOT
from helpers import run_gen

GEN = ROOT / "tests" / "gen" / "dicom_codecs.py"
SHAPE = (10, 40, 52)  # slices, rows, columns: small, anisotropic (0.8 x 0.7 x 2.5 mm), oblique


def _corpus(args, tag):
    """Run the generator once per (its source, args): the corpus is cached under out/tests by content."""
    key = hashlib.sha1(GEN.read_bytes() + repr(args).encode()).hexdigest()[:12]
    out = OUT / f"dicom_codecs_{tag}_{key}"
    if not (out / "manifest.json").exists():
        run_gen(GEN, out, *args)
    return out, json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="session")
def corpus():
    return _corpus(["--slices", SHAPE[0], "--rows", SHAPE[1], "--cols", SHAPE[2], "--bad"], "small")


def _read(fab, folder):
    return fab.addon.readers.read_volume(str(folder), fmt="dicom")


def _expected_affine(m):
    g = m["geometry"]
    n = m["shape"][0]
    aff = np.eye(4)
    aff[:3, 0] = np.array(g["row"]) * g["pixel_spacing"][1]
    aff[:3, 1] = np.array(g["col"]) * g["pixel_spacing"][0]
    aff[:3, 2] = (np.array(g["ipp_last"]) - np.array(g["ipp0"])) / (n - 1)
    aff[:3, 3] = g["ipp0"]
    return aff


def test_reference_series_geometry_and_values(fab, corpus):
    """The uncompressed twins import with the generator's geometry and values (what every syntax is held to)."""
    out, m = corpus
    for s, (slope, inter) in m["rescale"].items():
        vol = _read(fab, out / m["references"][s]["folder"])
        src = np.load(out / f"source_{s}.npy").astype(np.float64)
        assert vol.array.shape == tuple(m["shape"])
        np.testing.assert_array_equal(np.asarray(vol.array, np.float64), src * slope + inter)
        np.testing.assert_allclose(vol.affine, _expected_affine(m), atol=2e-4)
        assert abs(vol.affine[2, 2] - 2.5) < 1e-3 and vol.meta["modality"] == "CT"


def _syntax_keys():
    # the generator runs in .venv-gen (numpy 2, the encoders): read its keys as text
    text = GEN.read_text()
    block = text[text.index("SYNTAXES = {"):text.index("}\n", text.index("SYNTAXES = {"))]
    return [ln.split('"')[1] for ln in block.splitlines()[1:] if ln.strip().startswith('"')]


@pytest.mark.parametrize("key", _syntax_keys())
def test_syntax_imports_like_the_uncompressed_series(fab, corpus, key):
    out, m = corpus
    e = m["syntaxes"][key]
    slope, inter = m["rescale"][e["source"]]
    ref = _read(fab, out / m["references"][e["source"]]["folder"])
    vol = _read(fab, out / e["folder"])
    assert vol.array.shape == ref.array.shape == tuple(m["shape"])
    np.testing.assert_allclose(vol.affine, ref.affine, rtol=0, atol=1e-9)  # geometry: the same numbers
    got = np.asarray(vol.array, np.float64)
    want = np.asarray(ref.array, np.float64)
    if not e["lossy"]:
        np.testing.assert_array_equal(got, want)
        return
    # lossy: against an independent decoder of the same files (pylibjpeg: libjpeg / OpenJPEG) within the
    # libraries' rounding (JPEG-LS is exact integer arithmetic: 0; the 9/7 wavelet: 1 stored unit; the IDCTs of
    # libjpeg-turbo and libjpeg: measured 2 on 12-bit data), and against the source within the stated error
    oracle = np.load(out / e["oracle"]).astype(np.float64) * slope + inter
    tol = {"1.2.840.10008.1.2.4.81": 0, "1.2.840.10008.1.2.4.50": 2, "1.2.840.10008.1.2.4.51": 2}.get(e["uid"], 1)
    assert np.max(np.abs(got - oracle)) <= tol * slope, (key, np.max(np.abs(got - oracle)))
    err = np.abs(got - want) / slope
    if "bound" in e:  # JPEG-LS near-lossless guarantees |error| <= NEAR for every sample
        assert err.max() <= e["bound"], (key, err.max())
        assert err.max() == e["bound"]  # and the series really is lossy (the test would see a lossless decode)
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms <= e["oracle_rms_error"] + 0.5, (key, rms, e["oracle_rms_error"])
    assert rms > 0.1  # really lossy


def test_every_syntax_of_the_issue_is_in_the_corpus(corpus):
    _, m = corpus
    uids = {e["uid"] for e in m["syntaxes"].values()}
    for uid in ("1.2.840.10008.1.2.4.50", "1.2.840.10008.1.2.4.51", "1.2.840.10008.1.2.4.57",
                "1.2.840.10008.1.2.4.70", "1.2.840.10008.1.2.4.80", "1.2.840.10008.1.2.4.81",
                "1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.4.91", "1.2.840.10008.1.2.4.201",
                "1.2.840.10008.1.2.4.203", "1.2.840.10008.1.2.5", "1.2.840.10008.1.2.1.99", "1.2.840.10008.1.2.2"):
        assert uid in uids, uid


def test_decoding_runs_on_worker_threads_in_slice_order(fab, corpus):
    """decode_series hands each file to a pool thread; the planes come back in slice order whatever finishes
    first, the same with 1 and 4 workers."""
    D = fab.addon.readers.dicom
    out, m = corpus
    files = sorted(glob.glob(str(out / "j2k_lossless" / "*.dcm")))
    seen = set()
    notes = []

    def progress(fr, text):
        notes.append((fr, text))
        seen.add(threading.current_thread().name)

    one = D.decode_series(files, workers=1)
    four = D.decode_series(files, workers=4, progress=progress)
    assert len(one) == len(four) == len(files)
    src = np.load(out / "source_u12.npy")
    for k, ((a, s1, i1), (b, s2, i2)) in enumerate(zip(one, four)):
        np.testing.assert_array_equal(a, src[k])
        np.testing.assert_array_equal(b, src[k])
        assert (s1, i1) == (s2, i2) == (1.0, -1024.0)
    assert notes[-1][0] == 1.0 and f"{len(files)} of {len(files)}" in notes[-1][1]
    assert [f for f, _ in notes] == sorted(f for f, _ in notes)
    assert D.decode_workers() >= 1


def test_import_reports_decoding_progress_and_esc_cancels(fab, corpus, tmp_path, FabricaError):
    """The import's progress bar hears of each decoded slice; Esc during the decode stops it: ImportCancelled,
    no file left."""
    I = fab.addon.importer
    out, m = corpus
    folder = str(out / "htj2k_lossless")
    notes = []
    prep = I.prepare(folder, directory=str(tmp_path / "a"), progress=lambda f, t: notes.append((f, t)))
    assert prep.write is not None and prep.write["dens"].shape == SHAPE  # the .vdb: after create (docs/import.md)
    fab.addon.readback.forget(prep.vdb_file)
    dec = [t for _, t in notes if t.startswith("Decoded slice")]
    assert len(dec) >= 1 and dec[-1].startswith(f"Decoded slice {SHAPE[0]} of {SHAPE[0]}")
    assert "High-Throughput JPEG 2000" in dec[-1]
    fr = [f for f, _ in notes]
    assert fr == sorted(fr)
    calls = []

    def cancelled():
        calls.append(1)
        return len(calls) > 1  # Esc once the decode has started

    d = tmp_path / "b"
    with pytest.raises(I.ImportCancelled):
        I.prepare(folder, directory=str(d), cancelled=cancelled)
    assert not d.exists() or not os.listdir(d)
    # the decode itself stops at Esc: the queued slices are not decoded
    D = fab.addon.readers.dicom
    files = sorted(glob.glob(os.path.join(folder, "*.dcm"))) * 4
    calls.clear()
    with pytest.raises(FabricaError) as ei:
        D.decode_series(files, workers=1, cancelled=cancelled)
    done = int(str(ei.value).split("cancelled after ")[1].split(" of ")[0])
    assert done < len(files) // 2 and f"of {len(files)} slices" in str(ei.value)


@pytest.mark.parametrize("case,words", [
    ("truncated", ("cannot decode the JPEG 2000 Image Compression (Lossless Only) pixel data",)),
    ("corrupt", ("cannot decode the JPEG 2000 Image Compression (Lossless Only) pixel data",)),
    ("unsupported", ("is not one Fabrica can decode", "1.2.840.10008.1.2.4.102", "gdcmconv")),
])
def test_bad_compressed_frames_are_refused_naming_file_frame_reason(fab, corpus, tmp_path, case, words,
                                                                    FabricaError):
    I = fab.addon.importer
    out, m = corpus
    b = m["bad"][case]
    with pytest.raises(FabricaError) as ei:
        I.prepare(str(out / b["folder"]), directory=str(tmp_path))
    msg = str(ei.value)
    assert b["file"] in msg and f"slice {b['slice']} of {b['n_slices']}" in msg and "frame 1 of 1" in msg, msg
    for w in words:
        assert w in msg, msg
    if case != "unsupported":
        reason = msg.split("pixel data:", 1)[1].strip()
        assert len(reason) > 10, msg  # the decoder's reason is there
    assert not any(tmp_path.iterdir())  # nothing half-made


def test_pydicom_test_files_decode_like_an_independent_decoder(fab, tmp_path):
    """Files written by other encoders (pydicom's test files): JPEG extended 12-bit (JPEG-lossy.dcm: libjpeg
    refuses it, GDCM and libjpeg-turbo agree), JPEG baseline RGB, JPEG 2000 lossy/lossless,
    JPEG-LS lossless / near-lossless 16-bit, RLE, big-endian, each decoded by the extension as by GDCM."""
    import pydicom
    D = fab.addon.readers.dicom
    names = ["JPGExtended.dcm", "JPEG-lossy.dcm", "JPEG2000.dcm", "MR_small_jp2klossless.dcm", "MR_small_jpeg_ls_lossless.dcm",
             "JPEGLSNearLossless_16.dcm", "MR_small_RLE.dcm", "MR_small_bigendian.dcm", "SC_rgb_jpeg_dcmtk.dcm"]
    base = os.path.join(os.path.dirname(pydicom.__file__), "data", "test_files")
    files = [os.path.join(base, n) for n in names]
    run_gen(GEN.parent / "dicom_oracle.py", tmp_path, *files)
    for n, f in zip(names, files):
        ds = pydicom.dcmread(f)
        got = D.decode(f, ds)
        want = np.load(tmp_path / (n + ".npy"))
        assert got.shape == want.shape, n
        tol = 1 if ds.file_meta.TransferSyntaxUID in ("1.2.840.10008.1.2.4.51", "1.2.840.10008.1.2.4.50",
                                                       "1.2.840.10008.1.2.4.91") else 0
        assert np.max(np.abs(got.astype(np.int64) - want.astype(np.int64))) <= tol, n


def test_htj2k_decodes_through_openjpeg_where_the_wheel_has_no_openjph(fab, corpus, monkeypatch):
    """The macOS imagecodecs wheels carry no OpenJPH (test_zips): there HTJ2K goes through OpenJPEG, which must
    give the same voxels."""
    C = fab.addon.readers.dicom_codecs
    out, m = corpus
    ref = _read(fab, out / m["references"]["u12"]["folder"])
    for key in ("htj2k_lossless", "htj2k_lossy"):
        with_ojph = np.asarray(_read(fab, out / key).array)
        monkeypatch.setattr(C, "USE_OPENJPH", False)
        without = np.asarray(_read(fab, out / key).array)
        monkeypatch.setattr(C, "USE_OPENJPH", True)
        if key == "htj2k_lossless":
            np.testing.assert_array_equal(without, ref.array)
        assert np.max(np.abs(without.astype(np.int64) - with_ojph.astype(np.int64))) <= 1


def test_whole_imports_write_the_same_volume_for_every_lossless_syntax(fab, corpus, tmp_path):
    """The whole import (api.import_volume: read, decode, the Blender object, the .vdb written): the .vdb read
    back from disk holds the same voxels and grid transform for every lossless syntax as for the uncompressed
    series."""
    RB = fab.addon.readback
    out, m = corpus

    def imported(folder, name):
        obj = fab.api.import_volume(str(folder), directory=str(tmp_path), name=name, setup_scene=False,
                                    wait_for_cache=True)
        path = RB.vdb_path(obj.data)
        RB.forget(path)  # read the file itself, not the array the import seeded
        return obj, RB.read_cached(path)

    refs = {s: imported(out / r["folder"], f"ref_{s}")[1] for s, r in m["references"].items()}
    n = 0
    for key, e in m["syntaxes"].items():
        if e["lossy"]:
            continue
        obj, va = imported(out / e["folder"], key)
        ref = refs[e["source"]]
        assert obj.type == "VOLUME" and obj.name.startswith(key)
        np.testing.assert_array_equal(va.array, ref.array, err_msg=key)
        np.testing.assert_allclose(va.grid_affine, ref.grid_affine, rtol=0, atol=1e-9, err_msg=key)
        n += 1
    assert n >= 12
