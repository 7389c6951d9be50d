"""Effects that plug into the ray-march core. Each effect module has the same small shape:

    NAME      short identifier (also the property name and the GLSL include gpu_shaders/effects/<NAME>.glsl)
    SCOPE     'volume' or 'scene': where its Settings PropertyGroup is attached
    Settings  bpy PropertyGroup with its user controls (thesis values as defaults)
    enabled(settings) -> bool
    defines(settings) -> dict            compiled into the shader variant only when enabled
    prepare(ctx) -> None                 builds/looks up its derived data (cached) and GPU resources
    bind(ctx, shader) -> None            sets its uniforms and samplers
    post passes / numpy reference        where the effect needs them

The list below is the registry; an effect not listed is not compiled, built or shown.
"""
ALL = ()
