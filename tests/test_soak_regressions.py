"""Bugs the long runs (tools/benches/soak.py) found, pinned down."""
import numpy as np

import bpy

from helpers import add_camera, add_volume, compare_covered, render, set_ramp, setup_render


def test_vom_on_with_no_dvr_volume_renders(fab, tmp_out):
    """VOM switched on while every volume is in a MIP-family mode (no volume takes VOM): F12 finishes (it raised
    'uniform u_range not found') and matches the reference."""
    from test_render import RAMP, blob
    obj = add_volume(fab, blob(), np.eye(4), tmp_out, scale=0.1)
    set_ramp(obj, RAMP, (0, 1000))
    obj.data.fabrica.mode = "MIP"
    bpy.context.scene.fabrica.vom.enabled = True
    bpy.context.scene.fabrica.vom.halo_external = True
    add_camera((1.2, -4.0, 1.4), (1.2, 1.2, 1.2))
    setup_render(32, 32)
    rgba, _ = render(str(tmp_out / "vom_mip.png"))
    assert rgba[..., :3].max() > 0.1
    compare_covered(fab, rgba, mean=1.5e-5, mx=7e-3, min_cover=0.1, label="VOM on, MIP only")
