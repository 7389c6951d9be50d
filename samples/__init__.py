"""Synthetic sample volumes (phantoms) for Fabrica's demos, gallery and tests.

Not part of the Blender extension (``/samples/`` is excluded from the build). Pure numpy:

    from samples import phantoms
    array, affine, meta = phantoms.shepp_logan_3d(128)

``python samples/generate.py out/samples`` writes them all as NIfTI files.
"""
