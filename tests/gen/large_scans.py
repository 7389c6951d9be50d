"""Write one phantom scan with the writers other tools use (nibabel, pynrrd, tifffile, pydicom, numpy), for the
large-scan tests (tests/test_large_scans.py): the slab-wise crop / downsampling is compared with the whole read of
the same file.

    python large_scans.py OUT_DIR KIND NX NY NZ [DTYPE]
KIND: nii | nii.gz | nii-scaled (int16 with scl_slope 2, scl_inter -1024) | nrrd-raw | nrrd-gzip | tiff (one
multi-page file) | tiff-dir (one file per slice) | dicom (a classic series, rescale -1024) | raw | npy.
The phantom: v(x, y, z) = ((7 x + 13 y + 29 z) mod 2000) - 1000 (uint8: mod 256) in DTYPE (default int16);
spacing 0.7 x 0.9 x 2.5 mm, origin (-40, 30, 12) mm (LPS; NIfTI gets the RAS equivalent). Prints the path.
The file is reused when it exists (same name = same content).
"""
import os
import sys

import numpy as np

out, kind = sys.argv[1], sys.argv[2]
nx, ny, nz = (int(v) for v in sys.argv[3:6])
dtype = np.dtype(sys.argv[6] if len(sys.argv) > 6 else "int16")
SP = (0.7, 0.9, 2.5)
ORG = (-40.0, 30.0, 12.0)
name = f"phantom-{nx}x{ny}x{nz}-{dtype.name}-{kind.replace('.', '_')}"
os.makedirs(out, exist_ok=True)


def phantom():
    z, y, x = np.ogrid[:nz, :ny, :nx]
    v = (7 * x + 13 * y + 29 * z)
    if dtype == np.uint8:
        return (v % 256).astype(np.uint8)
    return ((v % 2000) - 1000).astype(dtype)


def done(p):
    print(p)
    sys.exit(0)


ext = {"nii": ".nii", "nii.gz": ".nii.gz", "nii-scaled": ".nii", "nrrd-raw": ".nrrd", "nrrd-gzip": ".nrrd",
       "tiff": ".tif", "tiff-dir": "", "dicom": "", "raw": ".raw", "npy": ".npy"}[kind]
path = os.path.join(out, name + ext)
if os.path.exists(path):
    done(path)
tmp = path + ".part"
a = phantom()  # [z, y, x]
if kind.startswith("nii"):
    import nibabel as nib
    aff = np.eye(4)
    aff[:3, :3] = np.diag(SP)
    aff[:3, 3] = ORG
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff
    data = a.transpose(2, 1, 0)
    img = nib.Nifti1Image(np.asfortranarray(data), ras)
    if kind == "nii-scaled":
        img.header.set_slope_inter(2.0, -1024.0)
        img = nib.Nifti1Image(np.asfortranarray(data).astype(np.int16), ras, img.header)
        img.header.set_slope_inter(2.0, -1024.0)
    tmp = path[:-len(ext)] + ".part" + ext
    nib.save(img, tmp)
    os.replace(tmp, path)
elif kind.startswith("nrrd"):
    import nrrd
    hdr = {"space": "left-posterior-superior", "space directions": np.diag(SP), "space origin": np.array(ORG),
           "encoding": "raw" if kind == "nrrd-raw" else "gzip"}
    nrrd.write(tmp, a.transpose(2, 1, 0), hdr, index_order="F")
    os.replace(tmp, path)
elif kind == "tiff":
    import tifffile
    tifffile.imwrite(tmp, a, photometric="minisblack")
    os.replace(tmp, path)
elif kind == "tiff-dir":
    import tifffile
    os.makedirs(tmp, exist_ok=True)
    for k in range(nz):
        tifffile.imwrite(os.path.join(tmp, f"slice_{k}.tif"), a[k], photometric="minisblack")
    os.replace(tmp, path)
elif kind == "dicom":
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    os.makedirs(tmp, exist_ok=True)
    series, study, frame = generate_uid(), generate_uid(), generate_uid()
    stored = (a.astype(np.int32) + 1024).astype(np.uint16)  # stored values, RescaleIntercept -1024
    for k in range(nz):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.SeriesInstanceUID, ds.StudyInstanceUID = "CT", series, study
        ds.FrameOfReferenceUID, ds.SeriesDescription = frame, "large-scan phantom"
        ds.Rows, ds.Columns = ny, nx
        ds.PixelSpacing = [SP[1], SP[0]]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [ORG[0], ORG[1], ORG[2] + SP[2] * k]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
        ds.InstanceNumber = k + 1
        ds.PixelData = stored[k].tobytes()
        # files named against the slice order, so the reader must sort by position
        ds.save_as(os.path.join(tmp, f"im{(k * 7919) % 100003:06d}.dcm"), enforce_file_format=True)
    os.replace(tmp, path)
elif kind == "raw":
    a.tofile(tmp)
    os.replace(tmp, path)
elif kind == "npy":
    np.save(tmp + ".npy", a)
    os.replace(tmp + ".npy", path)
else:
    raise SystemExit(f"unknown kind {kind}")
done(path)
