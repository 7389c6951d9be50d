"""Remove each guard of volumetric unsharp masking in turn (GLSL and numpy), rebuild, run the test that covers it:
every test must fail. The sources are restored after each run (and the zip rebuilt at the end).

    .venv/bin/python tools/unsharp_guards.py
"""
import os
import subprocess
from pathlib import Path

os.chdir(Path(__file__).resolve().parents[1])
G = "gpu_shaders/effects/unsharp/unsharp.glsl"
P = "addon/effects/unsharp/reference.py"  # the numpy reference
PL = "addon/effects/unsharp/levels.py"  # the level textures and their uv scale
MUT = [  # (guard, [(file, text, replacement)], pytest -k of the test that must then fail)
    ("L -> 0: black samples exit early, and k = 1 where L' = L (L = 0 included)",
     [(G, "  if (!(L > UNSHARP_L_MIN)) {\n    return col;\n  }\n", ""), (G, "return Lp == L ? 1.0 : Lp / L;", "return Lp / L;"),
      (P, "    ok = L > L_MIN\n", "    ok = L > -1.0\n"), (P, "return np.where(Lp == L, 1.0, Lp / L)", "return Lp / L")],
     "black_colours"),
    ("L = 100: L' <= max(L, 100)", [(G, "0.0, max(L, 100.0));", "0.0, 1e30);"),
                                   (P, "0.0, np.maximum(L, 100.0))", "0.0, 1e30)")], "white_is_never"),
    ("large strengths: gamut at constant L", [(G, "  if (m < 0.0) {", "  if (false) {"),
                                              (P, "    bad = m < 0\n", "    bad = m < -1e30\n")], "large_strengths"),
    ("constant volume: k = 1 keeps the Phong colour", [(G, "  if (kl == 1.0 && kd == 1.0 && w == 0.0) {", "  if (false) {"),
                                                       (G, "(kl == 1.0 && w == 0.0) ? col : ", ""),
                                                       (G, "(kd == 1.0 && w == 0.0) ? col : ", "")], "constant_volume"),
    ("1-voxel-thick structures: zero-opacity substitution",
     [(G, "c0.a > 0.0 ? 116.0 * unsharp_gy(c0.rgb * s.light.x + s.light.y) : u_unsharp_p.x * L",
       "116.0 * unsharp_gy(c0.rgb * s.light.x + s.light.y)"),
      (P, "np.where(c[:, 3] > 0, colour.rgb_to_lab(phong, space)[:, 0], plain[\"air\"] * L)",
       "colour.rgb_to_lab(phong, space)[:, 0]")], "one_voxel_thick"),
    ("level larger than an axis: ceil level shape in the uv scale",
     [(PL, "scale, _off = hierarchy.uv_scale(k, hierarchy.level_shape(item.array.shape, k))",
       "scale, _off = hierarchy.uv_scale(k, tuple(max(1, n // k) for n in item.array.shape))")], "larger_than_an_axis"),
    ("anisotropic spacing: per-axis uv scale", [(PL, "    return tuple(float(v) for v in scale)\n",
                                                 "    return tuple(float(scale[0]) for v in scale)\n")], "anisotropic"),
    ("level change between frames: texture keyed by k",
     [(PL, "return gpu_util.texture((\"level\", item.key, int(k)), make", "return gpu_util.texture((\"level\", item.key), make")],
     "cached_per_volume"),
]
res = []
for name, edits, test in MUT:
    orig = {}
    for f, a, b in edits:
        s = orig.get(f) or open(f).read()
        orig.setdefault(f, s)
    cur = dict(orig)
    ok = True
    for f, a, b in edits:
        if a not in cur[f]:
            print("PATTERN MISSING", name, a[:40])
            ok = False
        cur[f] = cur[f].replace(a, b)
    for f, s in cur.items():
        open(f, "w").write(s)
    try:
        subprocess.run("make -s build >out/unsharp_guards_build.log 2>&1", shell=True, check=True)
        r = subprocess.run(f"FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python -m pytest -c tests/pytest.ini -q tests/test_unsharp.py -k {test} 2>&1 | tail -3", shell=True, capture_output=True, text=True)
        out = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else "?"
    finally:
        for f, s in orig.items():
            open(f, "w").write(s)
    res.append((name, test, ok, out))
    print(name, "|", test, "|", out, flush=True)
subprocess.run("make -s build >out/unsharp_guards_build.log 2>&1", shell=True)
print("every guard caught" if all("failed" in r[3] and r[2] for r in res) else "SOME GUARD NOT CAUGHT")
