"""The one shape every segmentation reader returns (Slicer .seg.nrrd, label maps + class tables, DICOM SEG,
DICOM RTSTRUCT), and what the importer takes.

A segmentation is a list of **layers** on one voxel grid (its own: it may differ from the scan's and is resampled
by the importer), each an integer label map (nz, ny, nx) where 0 = no segment; each **segment** names the layer it
lives in and its value there. Segments of one layer never overlap; overlapping segments live in different
layers (Slicer's own model: a 4D .seg.nrrd stores one layer per 3D volume). A plain label map is one layer.

    Segment(value, name, color, layer=0, source_id="")   color: (r, g, b) in 0..1, or None (not in the file)
    SegmentationData(layers, affine, segments, meta, warnings)
    pack_masks(masks, affine, segments) -> SegmentationData     # boolean masks (one per segment) -> fewest layers
    first_fit(selections, segments, shape) -> layers           # the packing itself (masks or flat voxel indices)

No bpy; pure numpy. Readers raise FabricaError for bad input (see errors.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FabricaError


@dataclass
class Segment:
    value: int                 # the segment's value in its layer (> 0)
    name: str
    color: tuple | None = None  # (r, g, b) 0..1 as the file gives it, None when the file has none
    layer: int = 0
    source_id: str = ""        # the file's own id (Slicer SegmentN_ID, SEG SegmentNumber, ROINumber)


@dataclass
class SegmentationData:
    layers: list               # [np.ndarray (nz, ny, nx) integer], all of one shape, 0 = none
    affine: np.ndarray         # 4x4 index (i, j, k, 1) of a voxel centre -> LPS mm (as VolumeData.affine)
    segments: list             # [Segment]
    meta: dict = field(default_factory=dict)      # format, source path, referenced series / frame of reference
    warnings: list = field(default_factory=list)  # notes for the user (shown through the report system)

    @property
    def shape(self):
        return tuple(self.layers[0].shape) if self.layers else ()

    def check(self, what="the segmentation"):
        """Validate the invariants; raise FabricaError naming ``what``."""
        if not self.layers:
            raise FabricaError(f"{what}: holds no label layer")
        shp = self.layers[0].shape
        for i, L in enumerate(self.layers):
            if L.ndim != 3 or L.shape != shp or 0 in L.shape:
                raise FabricaError(f"{what}: layer {i} has shape {L.shape}, expected {shp} (non-empty, 3D)")
            if L.dtype.kind not in "iu":
                raise FabricaError(f"{what}: layer {i} has voxel type {L.dtype}, expected integers")
        seen = set()
        for s in self.segments:
            if not (0 <= s.layer < len(self.layers)):
                raise FabricaError(f"{what}: segment '{s.name}' names layer {s.layer}; there are "
                                   f"{len(self.layers)}")
            if s.value <= 0:
                raise FabricaError(f"{what}: segment '{s.name}' has value {s.value}; values must be > 0")
            if (s.layer, s.value) in seen:
                raise FabricaError(f"{what}: two segments share value {s.value} in layer {s.layer}")
            seen.add((s.layer, s.value))
        return self


def first_fit(selections, segments, shape):
    """Pack segments into the fewest layers, first fit in the given order: a segment goes into the first layer
    where it overlaps no segment already there (value 1, 2, ... within each layer; ``segments[i].layer`` and
    ``.value`` are set here). ``selections[i]`` picks segment i's voxels of a layer of ``shape`` (a boolean mask
    of that shape, or flat indices into a flat layer). Returns the uint16 layers."""
    layers, used = [], []
    for sel, s in zip(selections, segments):
        for li, L in enumerate(layers):
            if not np.any(L[sel]):
                break
        else:
            layers.append(np.zeros(shape, np.uint16))
            used.append(0)
            li = len(layers) - 1
        used[li] += 1
        layers[li][sel] = used[li]
        s.layer, s.value = li, used[li]
    if not layers:
        raise FabricaError("the segmentation holds no segment")
    return layers


def pack_masks(masks, affine, segments, meta=None, warnings=None) -> SegmentationData:
    """Boolean masks (one per segment, same shape) into the fewest layers (``first_fit``)."""
    if len(masks) != len(segments):
        raise FabricaError(f"pack_masks: {len(masks)} masks for {len(segments)} segments")
    masks = [np.asarray(m, dtype=bool) for m in masks]
    layers = first_fit(masks, segments, masks[0].shape if masks else ())
    return SegmentationData(layers, np.asarray(affine, float), list(segments), dict(meta or {}),
                            list(warnings or []))
