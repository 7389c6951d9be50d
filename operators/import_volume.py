"""File > Import > Medical Volume (NIfTI, NRRD/NHDR, DICOM folder, TIFF stack, raw, .npy, .vdb)."""
import os

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       IntVectorProperty, StringProperty)
from bpy_extras.io_utils import ImportHelper

from ..addon import importer, readers, tf
from ..addon.errors import FabricaError

_series_cache = {}
_estimate_cache = {}


def _max_texture():
    """GL_MAX_3D_TEXTURE_SIZE of this GPU (the main thread knows it; None: the import's default)."""
    try:
        import gpu
        return int(gpu.capabilities.max_texture_size_3d_get())
    except Exception:  # noqa: BLE001 - no GPU context here (background mode): the default
        return None


def _series_label(s):
    """One line of the series chooser: a classic series or one stack of an enhanced (multi-frame) file; time
    points are the Frame option."""
    name = s.get("description") or s["uid"][-12:]
    n = f"{s['n_slices']} slices"
    if s.get("n_frames", 1) > 1:
        n += f" x {s['n_frames']} {s.get('frame_axis') or 'frames'}: set Frame"
    kind = ", enhanced" if s.get("multiframe") else ""
    bad = " - cannot be imported" if s.get("error") else ""
    return f"{name} ({n}, {s.get('modality')}{kind}){bad}"


def _series_items(self, context):
    folder = self.filepath if os.path.isdir(self.filepath) else os.path.dirname(self.filepath)
    items = _series_cache.get(folder)
    if items is None:
        try:
            series = readers.list_dicom_series(folder) if os.path.isdir(folder) else []
        except Exception:  # noqa: BLE001 - no DICOM here: nothing to choose
            series = []
        items = [("AUTO", "Only / first series", "")] + [
            (s["uid"], _series_label(s), s.get("error") or s["uid"]) for s in series]
        _series_cache[folder] = items
    return items


class FABRICA_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import a CT/MRI scan as an OpenVDB volume rendered by Fabrica"""
    bl_idname = "fabrica.import_volume"
    bl_label = "Import Medical Volume"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default="*.nii;*.nii.gz;*.nrrd;*.nhdr;*.dcm;*.tif;*.tiff;*.npy;*.vdb;*.raw;*.img",
                                options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    format: EnumProperty(name="Format", default="AUTO", items=[
        ("AUTO", "Auto", "From the file extension (a folder: DICOM or TIFF)"),
        ("nifti", "NIfTI", ""), ("nrrd", "NRRD", ""), ("dicom", "DICOM Folder", ""), ("tiff", "TIFF Stack", ""),
        ("raw", "Raw", ""), ("npy", "NumPy", ""), ("vdb", "OpenVDB", "")])
    series: EnumProperty(name="DICOM Series", items=_series_items,
                         description="Which series of the folder to import")
    frame: IntProperty(name="Frame", default=-1, min=-1,
                       description="Frame of a 4D file, or time point of an enhanced DICOM stack (-1: the scan is 3D)")
    scale: FloatProperty(name="Scale (BU per mm)", default=importer.DEFAULT_SCALE, min=1e-6, max=1e3,
                         precision=4, description="Blender units per millimetre")
    preset: EnumProperty(name="Transfer Function", default="AUTO",
                         items=[("AUTO", "From Modality", "CT: skin + bone; MR: T1 head")] + tf.preset_items())
    labels_path: StringProperty(name="Segmentation", subtype="FILE_PATH",
                                description="Optional segmentation: a 3D Slicer .seg.nrrd, a NIfTI/NRRD label map, "
                                            "DICOM SEG or RTSTRUCT; on another grid it is resampled onto the scan's")
    labels_table: StringProperty(name="Class Table", subtype="FILE_PATH",
                                 description="Names (and colours) of a label map's values: ITK-SNAP label file, "
                                             "FreeSurfer / Slicer colour table, CSV or JSON; or type "
                                             "'totalsegmentator' for TotalSegmentator's classes")
    spacing: FloatVectorProperty(name="Spacing (mm)", default=(1.0, 1.0, 1.0), size=3, min=1e-6,
                                 description="Voxel size for TIFF, NumPy and raw files")
    raw_dims: IntVectorProperty(name="Raw Dimensions", default=(0, 0, 0), size=3, min=0)
    raw_dtype: EnumProperty(name="Raw Type", default="int16", items=[
        (t, t, "") for t in ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64")])
    raw_big_endian: BoolProperty(name="Big Endian", default=False)
    raw_header: IntProperty(name="Header Bytes", default=0, min=0)
    # the crop and downsampling belong to one scan: not remembered for the next import (SKIP_SAVE)
    downsample: IntVectorProperty(name="Downsample", default=(1, 1, 1), size=3, min=1, max=64, options={"SKIP_SAVE"},
                                  description="Integer factor per axis (x, y, z): each voxel is the mean of a block "
                                              "of source voxels (box filter), read slab by slab; for scans larger "
                                              "than the memory")
    use_crop: BoolProperty(name="Crop", default=False, options={"SKIP_SAVE"},
                           description="Import only a box of the scan (voxel indices), read slab by slab")
    crop_min: IntVectorProperty(name="Crop From", default=(0, 0, 0), size=3, min=0, options={"SKIP_SAVE"},
                                description="First voxel (x, y, z) of the box")
    crop_max: IntVectorProperty(name="Crop To", default=(0, 0, 0), size=3, min=0, options={"SKIP_SAVE"},
                                description="End of the box (x, y, z), exclusive; 0: the scan's end on that axis")
    if_too_large: EnumProperty(name="If Too Large", default="REFUSE", options={"SKIP_SAVE"}, items=[
        ("REFUSE", "Refuse", "Do not import a scan whose estimate exceeds the available memory: the message gives "
                             "the numbers and a downsampling factor that fits"),
        ("DOWNSAMPLE", "Downsample", "Downsample by the smallest factor that fits the available memory")],
        description="What an import does when the scan does not fit (the estimate is shown below)")
    setup_scene: BoolProperty(name="Set Up Scene", default=True,
                              description="Use the Fabrica render engine and aim the camera at the scan "
                                          "(a camera is added when the scene has none), so F12 shows it")

    background: BoolProperty(name="In the Background", default=True, options={"HIDDEN", "SKIP_SAVE"},
                             description="With a window: read in the background, with progress, Esc to "
                                         "cancel (the cache is always written in the background)")

    def _args(self):
        path = self.filepath
        if self.directory and (not path or os.path.isdir(path) or path.endswith(os.sep)):
            path = self.directory
        fmt = None if self.format == "AUTO" else self.format
        raw = None
        if (fmt == "raw") or (fmt is None and path.lower().endswith((".raw", ".img", ".bin"))):
            raw = readers.RawOptions(dims=tuple(self.raw_dims), dtype=self.raw_dtype,
                                     endian="big" if self.raw_big_endian else "little",
                                     spacing=tuple(self.spacing), header_bytes=self.raw_header)
        kw = {}
        if fmt in ("tiff", "npy") or path.lower().endswith((".tif", ".tiff", ".npy")):
            kw["spacing"] = tuple(self.spacing)
        kw.update(self._reduce())
        return path, dict(fmt=fmt, series_uid=None if self.series in ("AUTO", "") else self.series,
                          frame=None if self.frame < 0 else self.frame, raw=raw,
                          labels_path=bpy.path.abspath(self.labels_path) or None,
                          labels_table=self._table(), **kw)

    def _reduce(self):
        """The crop / downsampling options (only those set) and the GPU's 3D texture limit."""
        tex = _max_texture()
        kw = {"max_texture": tex} if tex else {}
        f = tuple(int(v) for v in self.downsample)
        if f != (1, 1, 1):
            kw["downsample"] = f
        elif self.if_too_large == "DOWNSAMPLE":
            kw["downsample"] = "auto"
        if self.use_crop:
            kw["crop"] = tuple((int(a), int(b) if b > 0 else None) for a, b in zip(self.crop_min, self.crop_max))
        return kw

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        for name in ("format", "series", "frame", "scale", "preset", "labels_path", "labels_table", "spacing",
                     "raw_dims", "raw_dtype", "raw_big_endian", "raw_header", "setup_scene"):
            layout.prop(self, name)
        box = layout.box()
        box.label(text="Large Scans")
        box.prop(self, "downsample")
        box.prop(self, "use_crop")
        if self.use_crop:
            box.prop(self, "crop_min")
            box.prop(self, "crop_max")
        box.prop(self, "if_too_large")
        for line in self._estimate_lines():
            box.label(text=line)

    def _estimate_lines(self):
        """The estimate of the chosen file with these options (cached: the header is read once per choice)."""
        try:
            path, kw = self._args()
        except (FabricaError, OSError):
            return []
        if not path or not os.path.exists(path):
            return []
        key = (path, repr(sorted(kw.items())), os.environ.get("FABRICA_MEMORY_LIMIT_MB"))
        if _estimate_cache.get("key") != key:
            opts = {k: v for k, v in kw.items() if k not in ("labels_table",)}
            opts["labels"] = bool(opts.pop("labels_path", None))
            try:
                text, _est, f = importer.estimate_text(path, **opts)
            except Exception as e:  # noqa: BLE001 - the dialog must draw whatever the file is
                text, f = f"No estimate: {e}", None
            lines = [text[i:i + 70] for i in range(0, len(text), 70)] if text else []
            if f is not None and f > 1:
                lines.append(f"Suggested: Downsample {f} x {f} x {f} (or crop)")
            _estimate_cache.update(key=key, lines=lines)
        return _estimate_cache["lines"]

    def _table(self):
        t = self.labels_table.strip()
        if not t:
            return None
        return t if t.lower() in ("totalsegmentator", "total") else bpy.path.abspath(t)

    def _report_error(self, e):
        if isinstance(e, FabricaError):
            self.report({"WARNING"} if isinstance(e, importer.ImportCancelled) else {"ERROR"}, str(e))
        elif isinstance(e, OSError):  # disk full, permissions, a cache folder that cannot be made
            self.report({"ERROR"}, f"Fabrica could not write the volume cache: {e.strerror or e} "
                                   f"({e.filename or importer.cache_dir()})")
        else:
            raise e

    def execute(self, context):
        try:
            importer.check_options(self.scale, self.preset)
            path, kw = self._args()
            if self.background and context.window is not None and not bpy.app.background:
                return self._start(context, path, kw)
            obj, warnings = importer.import_volume(context, path, scale=self.scale, preset=self.preset, **kw)
        except (FabricaError, OSError) as e:
            self._report_error(e)
            return {"CANCELLED"}
        return self._finish(context, obj, warnings)

    # ---------------------------------------------------------------- with a window: worker thread + modal
    def _start(self, context, path, kw):
        self._job = importer.ImportJob(path, importer.cache_dir(), **kw).start()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _stop(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}  # the rest of Blender keeps working
        context.window_manager.progress_update(int(100 * job.fraction))
        if context.workspace is not None:
            context.workspace.status_text_set(f"Fabrica: {job.text}  (Esc to cancel)")
        if not job.done:
            return {"RUNNING_MODAL"}
        self._stop(context)
        if job.error is not None:
            self._report_error(job.error)
            return {"CANCELLED"}
        try:
            obj, warnings = importer.create(context, job.prepared, scale=self.scale, preset=self.preset)
        except (FabricaError, OSError) as e:
            self._report_error(e)
            return {"CANCELLED"}
        return self._finish(context, obj, warnings)

    def _finish(self, context, obj, warnings):
        for w in warnings:
            self.report({"WARNING"}, w)
        if self.setup_scene:
            importer.set_up_scene(context, obj)
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Imported '{obj.name}' {tuple(obj.data['fabrica_dims'])} voxels"
                              + (" (its cache is written in the background)"
                                 if obj.data.get("fabrica_cache_pending") else ""))
        return {"FINISHED"}


class FABRICA_OT_cancel_cache_write(bpy.types.Operator):
    """Stop writing this volume's cache in the background: no file is left; the volume is drawn from memory until
    the file is closed (a saved file then needs Re-import from Source)"""
    bl_idname = "fabrica.cancel_cache_write"
    bl_label = "Cancel Cache Write"
    bl_options = {"REGISTER"}

    volume: StringProperty(name="Volume", default="", description="Volume datablock (empty: the active one)")

    def execute(self, context):
        from ..addon import cache_writer, readback
        vol = bpy.data.volumes.get(self.volume) if self.volume else getattr(context, "volume", None)
        path = readback.pending_path(vol) if vol is not None else None
        if path is None or not cache_writer.cancel(path):
            self.report({"WARNING"}, "Fabrica: no cache is being written for this volume")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Cancelled writing the cache of '{vol.name}' ({os.path.basename(path)})")
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(FABRICA_OT_import_volume.bl_idname, text="Medical Volume (Fabrica)")


def register():
    bpy.utils.register_class(FABRICA_OT_import_volume)
    bpy.utils.register_class(FABRICA_OT_cancel_cache_write)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    bpy.utils.unregister_class(FABRICA_OT_cancel_cache_write)
    bpy.utils.unregister_class(FABRICA_OT_import_volume)
