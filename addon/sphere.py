"""The colour-sphere object's vertex colours (DeMIP + colour sphere, thesis 6.2): shared by the volume settings
(recolour when the colours change) and the Add Colour Sphere operator."""
import numpy as np


def paint_sphere(obj, front, back):
    """Colour the sphere's vertices like the shader: mix(back, front, (z_local / r + 1) / 2)."""
    me = obj.data
    attr = me.color_attributes.get("Fabrica Sphere")
    if attr is None:
        attr = me.color_attributes.new("Fabrica Sphere", "FLOAT_COLOR", "POINT")
    co = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    r = np.linalg.norm(co, axis=1)
    s = np.where(r > 0, co[:, 2] / np.where(r > 0, r, 1.0), 0.0)
    f = (0.5 * (s + 1.0))[:, None]
    rgb = (1.0 - f) * np.asarray(back, float) + f * np.asarray(front, float)
    rgba = np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1)
    attr.data.foreach_set("color", rgba.ravel())
    me.color_attributes.active_color = attr
    me.update()
