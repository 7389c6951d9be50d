"""The effect's identity and its ray-march resources (the front door and the GPU side read them)."""

NAME = "extao"


SCOPE = "volume"


DEFINE = "USE_EXTAO"


MODES = ("DVR",)  # the modes that shade (the shade hook is DVR's)


HOOKS = {"shade": "extao_shade"}


SAMPLERS = [("FLOAT_3D", "u_extao")]  # its own R16F grid of the factor (without the gradient texture's w)


PUSH = [("VEC4", "u_extao_scale"), ("VEC4", "u_extao_offset"), ("VEC4", "u_extao_light")]
