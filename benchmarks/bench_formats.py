"""mcube's mesh writers and readers against the libraries that could replace them (issue #16, item 5).

    PYTHONPATH=src python benchmarks/bench_formats.py [--iso 300] [--repeat 5] [--bodies 8] [--no-memory] [--keep]

Mesh: ../shared/data/ct-pancreas/series at ``--iso`` (300 HU: the raw bone
surface, ~848 k faces; 200 HU: ~1.1 M), with area-weighted vertex normals
(what ``mcube extract`` writes into PLY/OBJ/GLB), split into ``--bodies``
named, coloured bodies (its largest connected components, the rest in the
last body) so OBJ/3MF/GLB carry names and colours as a label-map export
does; STL and PLY merge them, as mcube does. Without the shared data, the
CT-like bone of tests/meshes.py upsampled 3x (~0.5 M faces) stands in.

Per format, each writer is configured to write what mcube writes (the
adapter mcube would ship: header patched with ``SPACE=...``, STL binary
detection guard applied, PLY/OBJ normals kept, OBJ one ``o`` group per body
with float32-exact digits, GLB with the root node's mm->m / Y-up matrix and
linear colours), then every reader reads mcube's file:

* writers: mcube ``write_mesh``; trimesh 5 ``export_*``; meshio (STL/PLY/OBJ,
  no names/colours/space); lib3mf (3MF);
* readers: mcube ``read_mesh`` (STL: shared vertices merged exactly);
  ``trimesh.load(process=False)`` (STL: also ``process=True``, which merges
  the vertices as mcube's reader does; OBJ: also ``split_objects=True``, one
  mesh per ``o`` body as mcube's reader returns); ``meshio.read``; lib3mf (3MF,
  geometry, names and colours through numpy buffers).

The last column is what mcube's reader finds different in each written file
from what mcube writes: geometry at float32, body count, names, colours, the
``SPACE=`` marker (how they read in admesh, VTK and PrusaSlicer is tested in
tests/test_formats_consumers.py for mcube's files).

Rounds are interleaved (every implementation once per round, in rotating
order) after one warm-up each; wall and CPU seconds are medians over rounds,
ratios are medians of per-round ratios to mcube (these 2-core machines are
shared: read the ratios, CPU seconds first). Peak memory is the extra RSS of
one run in a fresh interpreter, libraries imported and the mesh loaded before
``/proc/self/clear_refs`` resets the high-water mark.
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import mcube_source  # noqa: E402

mcube_source.use()

from mcube.io.glb import TO_GLTF, srgb_to_linear  # noqa: E402
from mcube.io.mesh_read import read_mesh  # noqa: E402
from mcube.io.mesh_write import clean_name, merge, unit_normals, write_mesh  # noqa: E402
from mcube.io.stl import STL_DTYPE, guard_binary_detection, stl_header  # noqa: E402
from mcube.model import Mesh, Volume  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
COLORS = [(227, 218, 201), (221, 130, 101), (20, 5, 60), (128, 174, 128), (241, 214, 145), (177, 122, 101),
          (111, 184, 210), (216, 101, 79)]
FORMATS = ["stl", "ply", "obj", "3mf", "glb"]


# --------------------------------------------------------------------------
# the mesh
# --------------------------------------------------------------------------
def load_bodies(iso: float, n_bodies: int) -> tuple[list[Mesh], str]:
    from mcube.mesh.normals import mesh_normals
    from mcube.mesh.topology import face_components
    from mcube.stages.extract import extract_surface

    series = SHARED / "ct-pancreas" / "series"
    if series.exists():
        from mcube.io.load import load_volume

        mesh, what = extract_surface(load_volume(series), iso), f"ct-pancreas at iso {iso:g}"
    else:
        from meshes import ct_like_bone

        v = ct_like_bone()
        a = v.affine.copy()
        a[:3, :3] /= 3
        mesh = extract_surface(Volume(np.kron(v.data, np.ones((3, 3, 3), np.int16)), a), 300)
        what = "synthetic CT-like bone, upsampled 3x (shared data absent)"
    # Positions rounded to float32, as mcube's pipeline leaves them (mcube.pipeline) and every format stores them.
    mesh = mesh.copy_with(vertices=mesh.vertices.astype(np.float32).astype(np.float64))
    mesh = mesh.copy_with(normals=mesh_normals(mesh))
    _, lab = face_components(mesh.faces, mesh.n_vertices)
    sizes = np.bincount(lab)
    top = np.argsort(-sizes, kind="stable")[: n_bodies - 1]
    body_of = np.full(len(sizes), n_bodies - 1)
    body_of[top] = np.arange(len(top))
    bodies = []
    for b in range(n_bodies):
        f = mesh.faces[body_of[lab] == b]
        if not len(f):
            continue
        used, local = np.unique(f, return_inverse=True)
        bodies.append(Mesh(mesh.vertices[used], local.reshape(-1, 3), normals=mesh.normals[used],
                           name=f"body {b + 1}", label=b + 1, color=COLORS[b % len(COLORS)]))
    return bodies, what


def _names(meshes):
    return [clean_name(m.name, f"body_{i + 1}") for i, m in enumerate(meshes)]


# --------------------------------------------------------------------------
# writers: each library configured to write what mcube writes
# --------------------------------------------------------------------------
def tm_write_stl(meshes, path, space="LPS"):
    import trimesh
    from trimesh.exchange.stl import export_stl

    v, f, _, _ = merge(meshes)
    data = bytearray(export_stl(trimesh.Trimesh(v, f, process=False)))
    data[:80] = stl_header(space)
    guard_binary_detection(np.frombuffer(data, STL_DTYPE, offset=84))
    Path(path).write_bytes(data)


def tm_write_ply(meshes, path, space="LPS"):
    import trimesh
    from trimesh.exchange.ply import export_ply

    v, f, n, c = merge(meshes, colors=True)
    kw = {} if c is None else {"vertex_colors": np.column_stack([c, np.full(len(c), 255, np.uint8)])}
    tm = trimesh.Trimesh(v, f, vertex_normals=None if n is None else unit_normals(n), process=False, **kw)
    data = export_ply(tm, encoding="binary", vertex_normal=n is not None, include_attributes=False)
    comments = f"comment mcube SPACE={space}\ncomment units millimetre\n".encode()
    Path(path).write_bytes(data.replace(b"comment https://github.com/mikedh/trimesh\n", comments, 1))


def tm_write_obj(meshes, path, space="LPS"):
    import trimesh
    from trimesh.exchange.obj import export_obj

    normals = all(m.normals is not None for m in meshes)
    scene = trimesh.Scene()
    for m, name in zip(meshes, _names(meshes)):
        tm = trimesh.Trimesh(m.vertices, m.faces, vertex_normals=unit_normals(m.normals) if normals else None,
                             process=False)
        scene.add_geometry(tm, geom_name=name, node_name=name)
    # digits=9 fixed decimals: float32-exact for |x| >= 1/64 mm (mcube's %.9g is exact everywhere)
    text = export_obj(scene, include_normals=normals, include_color=False, include_texture=False, digits=9,
                      header=f"mcube SPACE={space}\n# units: millimetre")
    Path(path).write_text(text)


def tm_write_3mf(meshes, path, space="LPS"):
    import trimesh  # needs lxml; writes no colours (trimesh 5 has no basematerials export)

    scene = trimesh.Scene(metadata={"Application": "mcube", "Description": f"mcube SPACE={space}; units millimetre"})
    for m, name in zip(meshes, _names(meshes)):
        scene.add_geometry(trimesh.Trimesh(m.vertices, m.faces, process=False), geom_name=name, node_name=name)
    Path(path).write_bytes(scene.export(file_type="3mf"))


def tm_write_glb(meshes, path, space="LPS"):
    import trimesh
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    scene = trimesh.Scene()
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to="mcube", matrix=TO_GLTF[space])
    linear = {}
    for m, name in zip(meshes, _names(meshes)):
        kw = {}
        if m.color is not None:
            mat = PBRMaterial(name=name, baseColorFactor=list(m.color) + [255], metallicFactor=0.0, roughnessFactor=0.6)
            kw["visual"] = TextureVisuals(material=mat)
            linear[name] = srgb_to_linear(m.color).tolist() + [1.0]
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False,
                             vertex_normals=None if m.normals is None else unit_normals(m.normals), **kw)
        scene.add_geometry(tm, geom_name=name, node_name=name, parent_node_name="mcube")

    def post(tree):  # glTF colours are linear; trimesh would write the sRGB bytes / 255
        tree["asset"]["extras"] = {"mcube": {"space": space, "units": "millimeter"}}
        for mat in tree.get("materials", []):
            if mat.get("name") in linear:
                mat["pbrMetallicRoughness"]["baseColorFactor"] = linear[mat["name"]]

    Path(path).write_bytes(trimesh.exchange.gltf.export_glb(scene, tree_postprocessor=post))


def mio_writer(fmt):
    def write(meshes, path, space="LPS"):
        import meshio

        v, f, n, _ = merge(meshes)
        pd = {}
        if n is not None and fmt == "obj":
            pd = {"obj:vn": unit_normals(n)}
        elif n is not None and fmt == "ply":
            nn = unit_normals(n).astype(np.float32)
            pd = {"nx": nn[:, 0], "ny": nn[:, 1], "nz": nn[:, 2]}
        mesh = meshio.Mesh(v.astype(np.float32), [("triangle", f.astype(np.int32))], point_data=pd)
        meshio.write(str(path), mesh, file_format=fmt, **({"binary": True} if fmt in ("stl", "ply") else {}))

    return write


def l3_write_3mf(meshes, path, space="LPS"):
    import lib3mf
    from lib3mf import Lib3MF as L

    w = lib3mf.get_wrapper()
    model = w.CreateModel()
    model.SetUnit(L.ModelUnit.MilliMeter)
    md = model.GetMetaDataGroup()
    md.AddMetaData("", "Application", "mcube", "string", False)
    md.AddMetaData("", "Description", f"mcube SPACE={space}; units millimetre", "string", False)
    group = model.AddBaseMaterialGroup() if any(m.color is not None for m in meshes) else None
    objects = []
    for m, name in zip(meshes, _names(meshes)):
        obj = model.AddMeshObject()
        obj.SetName(name)
        f = m.faces
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        V = np.ascontiguousarray(m.vertices, np.float32)
        F = np.ascontiguousarray(f[keep], np.uint32)
        # The binding's SetGeometry copies element by element (3x slower); the C call takes the buffers.
        w.checkError(obj, w.lib.lib3mf_meshobject_setgeometry(
            obj._handle, ctypes.c_uint64(len(V)), (L.Position * len(V)).from_buffer(V),
            ctypes.c_uint64(len(F)), (L.Triangle * len(F)).from_buffer(F)))
        if m.color is not None:
            pid = group.AddMaterial(name, w.RGBAToColor(*[int(c) for c in m.color], 255))
            obj.SetObjectLevelProperty(group.GetResourceID(), pid)
        objects.append(obj)
    for obj in objects:
        model.AddBuildItem(obj, w.GetIdentityTransform())
    writer = model.QueryWriter("3mf")
    writer.SetDecimalPrecision(9)
    writer.WriteToFile(str(path))


# --------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------
def tm_read(process, **kw):
    def read(path):
        import trimesh

        return trimesh.load(str(path), process=process, **kw)

    return read


def mio_read(path):
    import meshio

    return meshio.read(str(path))


def l3_read_3mf(path):
    import lib3mf
    from lib3mf import Lib3MF as L

    w = lib3mf.get_wrapper()
    model = w.CreateModel()
    model.QueryReader("3mf").ReadFromFile(str(path))
    out, it = [], model.GetMeshObjects()
    while it.MoveNext():
        obj = it.GetCurrentMeshObject()
        nv, nt = obj.GetVertexCount(), obj.GetTriangleCount()
        V = np.empty((nv, 3), np.float32)
        F = np.empty((nt, 3), np.uint32)
        need = ctypes.c_uint64(0)
        w.checkError(obj, w.lib.lib3mf_meshobject_getvertices(obj._handle, ctypes.c_uint64(nv), need,
                                                              (L.Position * nv).from_buffer(V)))
        w.checkError(obj, w.lib.lib3mf_meshobject_gettriangleindices(obj._handle, ctypes.c_uint64(nt), need,
                                                                     (L.Triangle * nt).from_buffer(F)))
        rid, pid, has = obj.GetObjectLevelProperty()
        color = None
        if has:
            color = w.ColorToRGBA(model.GetBaseMaterialGroupByID(rid).GetDisplayColor(pid))[:3]
        out.append((obj.GetName(), color, V.astype(np.float64), F.astype(np.int64)))
    return out


WRITERS = {
    "stl": [("mcube", write_mesh), ("trimesh", tm_write_stl), ("meshio", mio_writer("stl"))],
    "ply": [("mcube", write_mesh), ("trimesh", tm_write_ply), ("meshio", mio_writer("ply"))],
    "obj": [("mcube", write_mesh), ("trimesh", tm_write_obj), ("meshio", mio_writer("obj"))],
    "3mf": [("mcube", write_mesh), ("trimesh", tm_write_3mf), ("lib3mf", l3_write_3mf)],
    "glb": [("mcube", write_mesh), ("trimesh", tm_write_glb)],
}
READERS = {
    "stl": [("mcube", read_mesh), ("trimesh", tm_read(False)), ("trimesh merged", tm_read(True)), ("meshio", mio_read)],
    "ply": [("mcube", read_mesh), ("trimesh", tm_read(False)), ("meshio", mio_read)],
    "obj": [("mcube", read_mesh), ("trimesh", tm_read(False)),
            ("trimesh objects", tm_read(False, split_objects=True, group_material=False)), ("meshio", mio_read)],
    "3mf": [("mcube", read_mesh), ("trimesh", tm_read(False)), ("lib3mf", l3_read_3mf)],
    "glb": [("mcube", read_mesh), ("trimesh", tm_read(False))],
}


# --------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------
def differences(path: Path, fmt: str, bodies: list[Mesh]) -> str:
    """What mcube's reader finds different in a written file from what mcube writes ("same" if nothing)."""
    import zipfile

    got = read_mesh(path)
    got = got if isinstance(got, list) else [got]
    out = []
    if fmt in ("stl", "ply"):  # bodies merged
        want = [np.concatenate([m.vertices[m.faces] for m in bodies])]
        have = [np.concatenate([m.vertices[m.faces] for m in got])]
    else:
        want, have = [m.vertices[m.faces] for m in bodies], [m.vertices[m.faces] for m in got]
        if len(got) != len(bodies):
            out.append(f"{len(got)} bodies of {len(bodies)}")
        elif [m.name for m in got] != [m.name for m in bodies]:
            out.append("names")
        if fmt in ("3mf", "glb") and [m.color for m in got] != [m.color for m in bodies]:
            out.append("colours")
    if [w.shape for w in want] == [h.shape for h in have]:
        w32 = np.concatenate(want).astype(np.float32)
        h32 = np.concatenate(have).astype(np.float32)
        off = int(np.count_nonzero(w32 != h32))
        if off:
            out.append(f"{off:,} coords ({off / w32.size:.2%}) off float32")
    elif len(got) == len(bodies):
        out.append("faces")
    head = path.read_bytes()[:4096]
    if fmt == "3mf":
        with zipfile.ZipFile(path) as zf:
            head = zf.open("3D/3dmodel.model").read(4096)
    if b"SPACE=LPS" not in head and b'"space":"LPS"' not in head:
        out.append("no space")
    return ", ".join(out) or "same"


def _status(key: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    return 0


def save_bodies(bodies, path: Path) -> None:
    arrays = {}
    for i, m in enumerate(bodies):
        arrays[f"v{i}"], arrays[f"f{i}"], arrays[f"n{i}"] = m.vertices, m.faces, m.normals
        arrays[f"c{i}"] = np.asarray(m.color, np.uint8)
    np.savez(path, count=len(bodies), **arrays)


def load_saved(path: Path) -> list[Mesh]:
    d = np.load(path)
    return [Mesh(d[f"v{i}"], d[f"f{i}"], normals=d[f"n{i}"], name=f"body {i + 1}", label=i + 1,
                 color=tuple(int(c) for c in d[f"c{i}"])) for i in range(int(d["count"]))]


def make_jobs(bodies, tmp: Path, formats):
    """(format, op, implementation, zero-argument callable, output path or None) for every measurement."""
    jobs = []
    for fmt in formats:
        for impl, fn in WRITERS[fmt]:
            path = tmp / f"{impl.replace(' ', '_')}.{fmt}"
            jobs.append((fmt, "write", impl, (lambda fn=fn, path=path: fn(bodies, path)), path))
        src = tmp / f"mcube.{fmt}"
        for impl, fn in READERS[fmt]:
            jobs.append((fmt, "read", impl, (lambda fn=fn, src=src: fn(src)), None))
    return jobs


def memory_child(tmp: Path, fmt: str, op: str, impl: str) -> None:
    """Run one job in this fresh process and print its extra peak RSS in MB."""
    import importlib

    for mod in ("trimesh", "trimesh.exchange.load", "meshio", "lib3mf", "mcube.io.stl", "mcube.io.ply", "mcube.io.obj",
                "mcube.io.threemf", "mcube.io.glb"):
        try:
            importlib.import_module(mod)
        except ImportError:
            pass
    bodies = load_saved(tmp / "bodies.npz")
    (job,) = [j for j in make_jobs(bodies, tmp / "mem", [fmt]) if j[1] == op and j[2] == impl]
    if op == "read":  # read the file the timing rounds wrote
        job = (fmt, op, impl, (lambda fn=dict(READERS[fmt])[impl]: fn(tmp / f"mcube.{fmt}")), None)
    gc.collect()
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")  # the high-water mark restarts from the current RSS
    base = _status("VmRSS:")
    job[3]()
    print(f"{(_status('VmHWM:') - base) / 2**20:.1f}")


def peak_extra_mb(tmp: Path, fmt: str, op: str, impl: str) -> float | None:
    """Extra peak RSS of one run in a fresh interpreter (a forked child would reuse this heap's free pages)."""
    import subprocess

    if not os.path.exists("/proc/self/clear_refs"):
        return None
    (tmp / "mem").mkdir(exist_ok=True)
    p = subprocess.run([sys.executable, __file__, "--memory-job", str(tmp), fmt, op, impl],
                       capture_output=True, text=True, timeout=900)
    try:
        return float(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iso", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--bodies", type=int, default=8)
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the written files (printed folder)")
    ap.add_argument("--memory-job", nargs=4, metavar=("TMP", "FORMAT", "OP", "IMPL"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_job:
        tmp, fmt, op, impl = args.memory_job
        return memory_child(Path(tmp), fmt, op, impl)
    formats = [f for f in args.formats.split(",") if f]

    bodies, what = load_bodies(args.iso, args.bodies)
    n_faces = sum(m.n_faces for m in bodies)
    print(f"mesh: {what}: {n_faces:,} faces, {sum(m.n_vertices for m in bodies):,} vertices, "
          f"{len(bodies)} bodies (largest {bodies[0].n_faces:,} faces), vertex normals, colours")
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {args.repeat} interleaved rounds after a warm-up\n")

    tmp = Path(tempfile.mkdtemp(prefix="bench_formats_"))
    save_bodies(bodies, tmp / "bodies.npz")
    jobs = make_jobs(bodies, tmp, formats)
    skipped = {}
    for fmt, op, impl, fn, _ in jobs:  # warm-up; the write jobs come first, so every file exists to read
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - a missing optional library is a note in the table
            skipped[(fmt, op, impl)] = f"{type(exc).__name__}: {exc}"[:90]
    live = [j for j in jobs if (j[0], j[1], j[2]) not in skipped]
    wall = {(j[0], j[1], j[2]): [] for j in live}
    cpu = {k: [] for k in wall}
    for rnd in range(args.repeat):
        order = live[rnd % len(live):] + live[: rnd % len(live)]
        for fmt, op, impl, fn, _ in order:
            gc.collect()
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[(fmt, op, impl)].append(time.perf_counter() - t0)
            cpu[(fmt, op, impl)].append(time.process_time() - c0)
    diffs = {(j[0], j[1], j[2]): differences(j[4], j[0], bodies) for j in live if j[1] == "write"}
    peaks = {}
    if not args.no_memory:
        for fmt, op, impl, fn, _ in live:
            peaks[(fmt, op, impl)] = peak_extra_mb(tmp, fmt, op, impl)

    hdr = (f"{'format':6} {'op':5} {'implementation':15} {'wall s':>7} {'cpu s':>7} {'wall/mcube':>10} "
           f"{'cpu/mcube':>9} {'peak +MB':>8} {'file MB':>7}  file read back by mcube")
    print(hdr)
    print("-" * len(hdr))
    for fmt, op, impl, _, path in jobs:
        key = (fmt, op, impl)
        if key in skipped:
            print(f"{fmt:6} {op:5} {impl:15} skipped: {skipped[key]}")
            continue
        ref = (fmt, op, "mcube")
        rw = statistics.median(a / b for a, b in zip(wall[key], wall[ref]))
        rc = statistics.median(a / max(b, 1e-9) for a, b in zip(cpu[key], cpu[ref]))
        peak = peaks.get(key)
        size = f"{path.stat().st_size / 2**20:7.1f}" if path is not None and path.exists() else ""
        peak = "" if peak is None else f"{peak:8.0f}"
        print(f"{fmt:6} {op:5} {impl:15} {statistics.median(wall[key]):7.3f} {statistics.median(cpu[key]):7.3f} "
              f"{rw:9.2f}x {rc:8.2f}x {peak:>8} {size:>7}  {diffs.get(key, '')}")
    print(f"\nload {os.getloadavg()[0]:.1f} at the end" + (f"; files in {tmp}" if args.keep else ""))
    if not args.keep:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
