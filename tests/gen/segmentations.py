"""Write segmentation files from known masks (run in .venv-gen: slicerio, pynrrd, nibabel, numpy 2).

    python segmentations.py OUT_DIR
    python segmentations.py --seg-nrrd MASKS.npz SPEC.json OUT.seg.nrrd   (tools/gallery_segmentation.py)

Writes into OUT_DIR:
- scan.nrrd: a 24 x 20 x 12 scan, 1 x 1.2 x 2.5 mm (anisotropic), LPS, with an origin;
- masks.npz: the known boolean masks (z, y, x) on the scan grid: grey, white, skull (nested: white inside grey,
  skull a shell overlapping grey's rim), and lm (a label map with values 1, 2, 7);
- three.seg.nrrd: grey/white/skull made disjoint (grey minus the others), one layer, Slicer names + colours;
- layers.seg.nrrd: grey, white, skull kept whole: overlapping segments in two layers (4D, first axis 'list');
- lm.nii.gz (RAS, as NIfTI stores it) + tables: lm.itksnap.txt, lm.fs.txt (FreeSurfer LUT), lm.ctbl (Slicer),
  lm.csv, lm.json; the tables name 1, 2, 7 and 9 (9 has no voxels);
- coarse.seg.nrrd: grey on a grid of 2x the spacing, rotated axes order, shifted (another grid);
- far.seg.nrrd: a segment 1 m away (no overlap);
- expect.json: names, colours, label values per file.
"""
import json
import os
import sys

import nibabel as nib
import nrrd
import numpy as np
import slicerio

if sys.argv[1] == "--seg-nrrd":
    # MASKS.npz: 'affine' (4x4 index -> LPS) and one (z, y, x) bool mask per segment; SPEC.json: [{key, name,
    # color}]: the masks packed into the fewest layers (first fit), written by slicerio
    z = np.load(sys.argv[2])
    spec = json.load(open(sys.argv[3]))
    aff = z["affine"]
    layers, segs = [], []
    for n, sp in enumerate(spec):
        m = z[sp["key"]]
        for li, L in enumerate(layers):
            if not np.any(L[m]):
                break
        else:
            layers.append(np.zeros(m.shape, np.uint8))
            li = len(layers) - 1
        v = int(layers[li].max()) + 1
        layers[li][m] = v
        segs.append({"id": f"Segment_{n + 1}", "name": sp["name"], "color": sp["color"], "labelValue": v,
                     "layer": li})
    vox = layers[0].transpose(2, 1, 0) if len(layers) == 1 else np.stack([L.transpose(2, 1, 0) for L in layers])
    slicerio.write_segmentation(sys.argv[4], {"voxels": vox, "ijkToLPS": aff, "encoding": "gzip", "segments": segs,
                                              "containedRepresentationNames": ["Binary labelmap"],
                                              "masterRepresentation": "Binary labelmap"})
    print(f"{len(segs)} segments in {len(layers)} layers")
    sys.exit(0)

out = sys.argv[1]
os.makedirs(out, exist_ok=True)
NZ, NY, NX = 12, 20, 24
SP = np.array([1.0, 1.2, 2.5])
ORG = np.array([-11.0, 7.5, 30.0])
AFF = np.eye(4)
AFF[:3, :3] = np.diag(SP)
AFF[:3, 3] = ORG

k, j, i = np.meshgrid(np.arange(NZ), np.arange(NY), np.arange(NX), indexing="ij")
x, y, z = i * SP[0], j * SP[1], k * SP[2]
c = np.array([11.5, 11.4, 13.75])
r = np.sqrt(((x - c[0]) / 1.0) ** 2 + ((y - c[1]) / 0.95) ** 2 + ((z - c[2]) / 1.1) ** 2)
grey = r < 9.0
white = r < 5.0
skull = (r >= 7.5) & (r < 11.0) & (z < 20)
scan = (100 * grey + 50 * white + 300 * skull + 5 * np.sin(i)).astype(np.float32)
lm = np.zeros((NZ, NY, NX), np.int16)
lm[grey] = 1
lm[white] = 2
lm[(x < 5) & (y < 5)] = 7
np.savez(os.path.join(out, "masks.npz"), grey=grey, white=white, skull=skull, lm=lm)


def nrrd_header(aff):
    return {"space": "left-posterior-superior", "space directions": aff[:3, :3].T, "space origin": aff[:3, 3],
            "kinds": ["domain"] * 3}


nrrd.write(os.path.join(out, "scan.nrrd"), scan.transpose(2, 1, 0), nrrd_header(AFF))

NAMES = {"grey": ("Grey matter", [0.7, 0.55, 0.5]), "white": ("White matter", [0.95, 0.93, 0.85]),
         "skull": ("Skull base", [0.9, 0.85, 0.3])}


def seg_dict(voxels, aff, segments):
    return {"voxels": voxels, "ijkToLPS": aff, "encoding": "gzip", "segments": segments,
            "containedRepresentationNames": ["Binary labelmap"], "masterRepresentation": "Binary labelmap"}


def segment(n, key, value, layer):
    name, col = NAMES[key]
    return {"id": f"Segment_{n}", "name": name, "color": col, "labelValue": value, "layer": layer,
            "extent": [0, NX - 1, 0, NY - 1, 0, NZ - 1]}


# one layer: disjoint (white, then skull over grey's rim, the rest grey); label values 3, 5, 9
one = np.zeros((NZ, NY, NX), np.uint8)
one[grey] = 3
one[skull] = 9
one[white] = 5
expect = {"three": [("grey", 3, (grey & ~white & ~skull)), ("white", 5, white), ("skull", 9, skull & ~white)]}
segs = [segment(1, "grey", 3, 0), segment(2, "white", 5, 0), segment(3, "skull", 9, 0)]
slicerio.write_segmentation(os.path.join(out, "three.seg.nrrd"), seg_dict(one.transpose(2, 1, 0), AFF, segs))

# two layers: layer 0 = grey (1) ; layer 1 = white (1) and skull (2) (they are disjoint)
L0 = grey.astype(np.uint8)
L1 = np.zeros_like(L0)
L1[white] = 1
L1[skull] = 2
vox = np.stack([L0.transpose(2, 1, 0), L1.transpose(2, 1, 0)])
segs = [segment(1, "grey", 1, 0), segment(2, "white", 1, 1), segment(3, "skull", 2, 1)]
slicerio.write_segmentation(os.path.join(out, "layers.seg.nrrd"), seg_dict(vox, AFF, segs))

# a label map in NIfTI (RAS): negate x and y of the LPS affine
ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ AFF
nib.save(nib.Nifti1Image(lm.transpose(2, 1, 0), ras), os.path.join(out, "lm.nii.gz"))
TABLE = {1: ("Grey matter", (179, 140, 128)), 2: ("White matter", (242, 237, 217)), 7: ("Corner", (20, 40, 250)),
         9: ("Nothing here", (1, 2, 3))}
# the same table in each text format the readers know: (file, header, one line per label)
TEXT_TABLES = [
    ("lm.itksnap.txt", '# ITK-SNAP Label Description File\n#  IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL\n'
                       '    0     0    0    0        0  0  0    "Clear Label"\n',
     lambda v, n, R, G, B: f'  {v:3d}   {R:3d}  {G:3d}  {B:3d}        1  1  1    "{n}"\n'),
    ("lm.fs.txt", "#No. Label Name:                R   G   B   A\n0   Unknown     0   0   0   0\n",
     lambda v, n, R, G, B: f"{v:<4d}{n.replace(' ', '_'):<30s}{R:4d}{G:4d}{B:4d}   0\n"),
    ("lm.ctbl", "# Color table file lm.ctbl\n# 5 values\n0 Background 0 0 0 0\n",
     lambda v, n, R, G, B: f"{v} {n.replace(' ', '_')} {R} {G} {B} 255\n"),
    ("lm.csv", "id,name,r,g,b\n", lambda v, n, R, G, B: f"{v},{n},{R},{G},{B}\n"),
]
for fname, header, line in TEXT_TABLES:
    with open(os.path.join(out, fname), "w") as f:
        f.write(header + "".join(line(v, n, R, G, B) for v, (n, (R, G, B)) in TABLE.items()))
with open(os.path.join(out, "lm.json"), "w") as f:
    json.dump({str(v): {"name": n, "color": [R / 255, G / 255, B / 255]} for v, (n, (R, G, B)) in TABLE.items()}, f)

# another grid: 2x spacing, axes stored in (y, x, z) order with y flipped, shifted by half a coarse voxel
CA = np.zeros((4, 4))
CA[:3, 0] = (0, -2 * SP[1], 0)   # coarse axis 0 runs along -y
CA[:3, 1] = (2 * SP[0], 0, 0)    # axis 1 along x
CA[:3, 2] = (0, 0, 2 * SP[2])    # axis 2 along z
CA[:3, 3] = ORG + (0.5, 24.3, 1.0)  # no scan centre half-way between two (ties: see resample)
CA[3, 3] = 1
cn = (12, 14, 7)  # coarse sizes along its axes 0, 1, 2
a0, a1, a2 = np.meshgrid(*[np.arange(n) for n in cn], indexing="ij")
pw = CA[:3, 0, None, None, None] * a0 + CA[:3, 1, None, None, None] * a1 + CA[:3, 2, None, None, None] * a2 \
    + CA[:3, 3, None, None, None]
rc = np.sqrt(((pw[0] - ORG[0] - c[0]) / 1.0) ** 2 + ((pw[1] - ORG[1] - c[1]) / 0.95) ** 2
             + ((pw[2] - ORG[2] - c[2]) / 1.1) ** 2)
coarse = (rc < 9.0).astype(np.uint8)  # indexed (a0, a1, a2): the file's own axis order
slicerio.write_segmentation(os.path.join(out, "coarse.seg.nrrd"),
                            seg_dict(coarse, CA, [segment(1, "grey", 1, 0)]))
np.save(os.path.join(out, "coarse_affine.npy"), CA)
np.save(os.path.join(out, "coarse_voxels.npy"), coarse)
FA = AFF.copy()
FA[:3, 3] += 1000.0
slicerio.write_segmentation(os.path.join(out, "far.seg.nrrd"),
                            seg_dict(one.transpose(2, 1, 0), FA, [segment(1, "grey", 3, 0)]))
json.dump({"names": {k: v[0] for k, v in NAMES.items()}, "colors": {k: v[1] for k, v in NAMES.items()},
           "table": {str(v): [n, [R / 255, G / 255, B / 255]] for v, (n, (R, G, B)) in TABLE.items()}},
          open(os.path.join(out, "expect.json"), "w"))
print("ok")
