"""Animated glTF 2.0 binary (.glb) export with morph targets, and a decoder for it.

Layout written by :func:`write_animated_glb` (one buffer, every bufferView 4-byte aligned):

- one mesh / one primitive (TRIANGLES): ``POSITION`` = ``base`` (default frames[0]), ``indices``
  (uint32), optional smooth ``NORMAL``; a material with a skin-like base colour;
- K morph targets: target k has ``POSITION`` = frames[k] - base (and ``NORMAL`` deltas when normals
  are written), accessor ``min``/``max`` set as the spec requires; ``mesh.extras.targetNames``
  names them ``frame_000``... (Blender and three.js read these as shape key / morph names);
- one animation: a ``weights`` channel on the mesh node whose sampler has input = K key times
  (k / fps seconds) and output = K x K one-hot weights, so key frame k shows exactly frames[k] and
  LINEAR interpolation blends consecutive frames (STEP holds them).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import AnimateMeError
from ..mesh.io import check_face_array, check_frame_array
from ..utils import atomic_path

__all__ = ["write_animated_glb", "read_glb_morph_targets", "decode_accessor", "write_textured_glb",
           "read_textured_glb"]

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
              5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    from .render import unit_vertex_normals

    n = unit_vertex_normals(v, f).astype(np.float32)
    return n / np.linalg.norm(n, axis=1, keepdims=True)   # unit length in float32 too


def _check_inputs(frames, faces):
    fr = check_frame_array(frames, nonempty_vertices=True)
    if not np.issubdtype(fr.dtype, np.number):
        raise AnimateMeError(f"frames: expected numbers, found dtype {fr.dtype}")
    fr = fr.astype(np.float32)
    if not np.all(np.isfinite(fr)):
        raise AnimateMeError("frames: expected finite coordinates, found NaN/inf")
    return fr, check_face_array(faces, fr.shape[1], nonempty=True)


class _Buffer:
    """The single binary buffer of a .glb being written: 4-byte aligned bufferViews and accessors
    (``min``/``max`` where the spec asks for them)."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list = []
        self.accessors: list = []

    def _align(self) -> None:
        while len(self.blob) % 4:
            self.blob.append(0)

    def view(self, raw: bytes, target: int | None = None, stride: int | None = None) -> int:
        import pygltflib as g

        self._align()
        bv = g.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(raw))
        if target is not None:
            bv.target = target
        if stride is not None:
            bv.byteStride = int(stride)
        self.blob.extend(raw)
        self.views.append(bv)
        return len(self.views) - 1

    def add(self, arr: np.ndarray, atype: str, ctype: int, target: int | None, minmax: bool) -> int:
        import pygltflib as g

        arr = np.ascontiguousarray(arr)
        count = arr.shape[0]
        acc = g.Accessor(bufferView=self.view(arr.tobytes(), target), byteOffset=0, componentType=ctype,
                         count=int(count), type=atype)
        if minmax:
            flat = arr.reshape(count, -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def add_vec3_int(self, arr: np.ndarray, dtype, ctype: int, normalized: bool, minmax: bool) -> int:
        """A VEC3 vertex attribute of 8/16-bit integers, each element padded to 4 / 8 bytes
        (glTF requires vertex attribute elements to be 4-byte aligned; KHR_mesh_quantization)."""
        import pygltflib as g

        a = np.asarray(arr)
        padded = np.zeros((a.shape[0], 4), dtype=dtype)
        padded[:, :3] = a
        stride = padded.itemsize * 4
        acc = g.Accessor(bufferView=self.view(padded.tobytes(), g.ARRAY_BUFFER, stride=stride), byteOffset=0,
                         componentType=ctype, count=int(a.shape[0]), type="VEC3", normalized=bool(normalized))
        if minmax:
            acc.min = [int(x) for x in a.min(axis=0)]
            acc.max = [int(x) for x in a.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def save(self, gltf, path: Path) -> Path:
        """Attach the buffer to ``gltf`` (a pygltflib.GLTF2) and write it atomically to ``path``."""
        import pygltflib as g

        self._align()
        gltf.accessors = self.accessors
        gltf.bufferViews = self.views
        gltf.buffers = [g.Buffer(byteLength=len(self.blob))]
        gltf.set_binary_blob(bytes(self.blob))
        with atomic_path(path) as tmp:
            gltf.save_binary(str(tmp))
        return path


def _check_fps(fps) -> float:
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise AnimateMeError(f"fps: expected a positive number, found {fps}")
    return fps


def _load_glb(path):
    """(gltf, blob) of a .glb file, or a one-line AnimateMeError naming it."""
    import pygltflib as g

    path = Path(path)
    if not path.is_file():
        raise AnimateMeError(f"{path}: expected a .glb file, found nothing")
    try:
        gltf = g.GLTF2().load_binary(str(path))
    except Exception as e:  # noqa: BLE001 - pygltflib raises many kinds
        raise AnimateMeError(f"{path}: expected a glTF binary, found unreadable data ({type(e).__name__})") from None
    return gltf, gltf.binary_blob()


def write_animated_glb(path, frames, faces, fps: float = 25, base=None, normals: bool = True,
                       interpolation: str = "LINEAR", color=(0.8, 0.68, 0.6),
                       name: str = "animateme", quantize: bool = False) -> Path:
    """Write an animation as a .glb with one morph target per frame.

    frames: float [K,N,3] metres; faces: int [F,3]; fps: key frames per second (key k at k/fps s;
    also ``extras.fps``); base: float [N,3] rest shape (default frames[0]); normals: also write
    smooth unit NORMALs (base and per-target deltas); interpolation: "LINEAR" or "STEP".
    quantize: KHR_mesh_quantization (about half the size): positions and position deltas as int16
    on one grid (the node's ``scale``/``translation`` map it back to metres; step
    = the animation's half-extent / 32767, a few micrometres on a face), normals as normalised
    int16 and normal deltas as normalised int8 (clamped to [-1, 1]: 1/127 steps).
    Written atomically; returns the path.
    """
    import pygltflib as g

    path = Path(path)
    fr, f = _check_inputs(frames, faces)
    k, n, _ = fr.shape
    fps = _check_fps(fps)
    interpolation = str(interpolation).upper()
    if interpolation not in ("LINEAR", "STEP"):
        raise AnimateMeError(f"interpolation: expected LINEAR or STEP, found {interpolation!r}")
    if base is None:
        b = fr[0].copy()
    else:
        b = np.asarray(base, dtype=np.float32)
        if b.shape != (n, 3) or not np.all(np.isfinite(b)):
            raise AnimateMeError(f"base: expected finite float [{n},3], found shape {list(b.shape)}")

    buf = _Buffer()
    add = buf.add

    idx = add(f.reshape(-1).astype(np.uint32), "SCALAR", g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER, True)
    node_kw = {}
    if quantize:
        lo = np.minimum(fr.min(axis=(0, 1)), b.min(0)).astype(np.float64)
        hi = np.maximum(fr.max(axis=(0, 1)), b.max(0)).astype(np.float64)
        centre = (lo + hi) / 2
        reach = max(float((hi - lo).max()) / 2, float(np.abs(fr - b[None]).max(initial=0)), 1e-9)
        step = reach / 32766.0   # positions and base-relative deltas both fit int16
        node_kw = {"translation": [float(x) for x in centre], "scale": [step] * 3}

        def grid(x):
            return np.rint((np.asarray(x, np.float64) - centre) / step).astype(np.int32)

        qb = grid(b)
        pos = buf.add_vec3_int(qb.astype(np.int16), np.int16, g.SHORT, False, True)
    else:
        pos = add(b, "VEC3", g.FLOAT, g.ARRAY_BUFFER, True)
    attrs = g.Attributes(POSITION=pos)
    base_n = None
    if normals:
        base_n = _vertex_normals(b, f)
        if quantize:
            qn = np.rint(base_n * 32767.0).astype(np.int16)
            attrs.NORMAL = buf.add_vec3_int(qn, np.int16, g.SHORT, True, False)
            base_n = qn.astype(np.float32) / 32767.0   # deltas are relative to what is stored
        else:
            attrs.NORMAL = add(base_n, "VEC3", g.FLOAT, g.ARRAY_BUFFER, False)
    targets = []
    for i in range(k):
        if quantize:
            t = g.Attributes(POSITION=buf.add_vec3_int((grid(fr[i]) - qb).astype(np.int16), np.int16, g.SHORT,
                                                       False, True))
        else:
            t = g.Attributes(POSITION=add(fr[i] - b, "VEC3", g.FLOAT, g.ARRAY_BUFFER, True))
        if normals:
            dn = _vertex_normals(fr[i], f) - base_n
            if quantize:
                t.NORMAL = buf.add_vec3_int(np.rint(np.clip(dn, -1, 1) * 127.0).astype(np.int8), np.int8, g.BYTE,
                                            True, False)
            else:
                t.NORMAL = add(dn, "VEC3", g.FLOAT, g.ARRAY_BUFFER, False)
        targets.append(t)
    times = (np.arange(k, dtype=np.float64) / fps).astype(np.float32)
    t_acc = add(times, "SCALAR", g.FLOAT, None, True)
    w_acc = add(np.eye(k, dtype=np.float32).reshape(-1), "SCALAR", g.FLOAT, None, False)

    col = [float(c) for c in np.clip(np.asarray(color, dtype=np.float64).reshape(3), 0, 1)] + [1.0]
    material = g.Material(
        name="skin",
        pbrMetallicRoughness=g.PbrMetallicRoughness(baseColorFactor=col, metallicFactor=0.0,
                                                    roughnessFactor=0.6),
        doubleSided=False,
    )
    target_names = [f"frame_{i:03d}" for i in range(k)]
    prim = g.Primitive(attributes=attrs, indices=idx, material=0, mode=g.TRIANGLES, targets=targets)
    mesh = g.Mesh(name=name, primitives=[prim], weights=[0.0] * k,
                  extras={"targetNames": target_names})
    anim = g.Animation(
        name="expression",
        samplers=[g.AnimationSampler(input=t_acc, output=w_acc, interpolation=interpolation)],
        channels=[g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=0, path="weights"))],
    )
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="animateme"),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(mesh=0, name=name, **node_kw)],
        meshes=[mesh],
        materials=[material],
        animations=[anim],
        extras={"fps": fps, "frames": k, "vertices": n, "faces": int(len(f)), "quantized": bool(quantize)},
    )
    if quantize:
        gltf.extensionsUsed = ["KHR_mesh_quantization"]
        gltf.extensionsRequired = ["KHR_mesh_quantization"]
    return buf.save(gltf, path)


def decode_accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    """Decode accessor ``index`` of a loaded pygltflib.GLTF2 with binary ``blob`` into an array
    [count, ncomp] (or [count] for SCALAR). Handles byteStride; sparse accessors are rejected."""
    acc = gltf.accessors[index]
    if acc.sparse is not None:
        raise AnimateMeError(f"accessor {index}: expected a dense accessor, found sparse")
    if acc.componentType not in _COMPONENT or acc.type not in _NCOMP:
        raise AnimateMeError(f"accessor {index}: unsupported componentType/type {acc.componentType}/{acc.type}")
    dtype = np.dtype(_COMPONENT[acc.componentType]).newbyteorder("<")
    nc = _NCOMP[acc.type]
    if acc.bufferView is None:
        out = np.zeros((acc.count, nc), dtype=dtype)
    else:
        bv = gltf.bufferViews[acc.bufferView]
        start = (bv.byteOffset or 0) + (acc.byteOffset or 0)
        elem = dtype.itemsize * nc
        stride = bv.byteStride or elem
        need = stride * (acc.count - 1) + elem if acc.count else 0
        if (acc.byteOffset or 0) + need > bv.byteLength or start + need > len(blob):
            raise AnimateMeError(f"accessor {index}: expected data inside its bufferView/buffer, found overrun")
        if stride == elem:
            out = np.frombuffer(blob, dtype=dtype, count=acc.count * nc, offset=start).reshape(acc.count, nc)
        else:
            raw = np.frombuffer(blob, dtype=np.uint8, count=need, offset=start)
            rows = np.lib.stride_tricks.as_strided(raw, shape=(acc.count, elem), strides=(stride, 1))
            out = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, nc)
    out = out.astype(dtype.newbyteorder("="))
    if acc.normalized and np.issubdtype(out.dtype, np.integer):   # the spec's dequantisation
        info = np.iinfo(out.dtype)
        out = np.maximum(out.astype(np.float32) / float(info.max), -1.0).astype(np.float32)
    return out[:, 0] if nc == 1 else out


def read_glb_morph_targets(path):
    """Decode a .glb written by :func:`write_animated_glb` (or any with one morph-target mesh).

    Returns ``(base float32 [N,3], targets float32 [K,N,3] ABSOLUTE positions (base + delta),
    faces int64 [F,3], times float32 [K] (animation key times in s; empty if no animation))``.
    """
    gltf, blob = _load_glb(path)
    if not gltf.meshes or not gltf.meshes[0].primitives or blob is None:
        raise AnimateMeError(f"{path}: expected a mesh with a binary buffer, found none")
    prim = gltf.meshes[0].primitives[0]
    if prim.attributes.POSITION is None:
        raise AnimateMeError(f"{path}: expected a POSITION attribute, found none")
    base = decode_accessor(gltf, blob, prim.attributes.POSITION).astype(np.float32)
    if prim.indices is not None:
        faces = decode_accessor(gltf, blob, prim.indices).astype(np.int64).reshape(-1, 3)
    else:
        faces = np.arange(len(base), dtype=np.int64).reshape(-1, 3)
    targets = []
    for t in prim.targets or []:
        pos = t.POSITION if not isinstance(t, dict) else t.get("POSITION")
        if pos is None:
            delta = np.zeros_like(base)
        else:
            delta = decode_accessor(gltf, blob, pos).astype(np.float32)
        targets.append(base + delta)
    targets = np.stack(targets) if targets else np.zeros((0,) + base.shape, np.float32)
    node = next((nd for nd in gltf.nodes or [] if nd.mesh == 0), None)
    if node is not None and (node.scale is not None or node.translation is not None):
        # quantised files (KHR_mesh_quantization) keep the grid's step and centre on the node
        sc = np.asarray(node.scale if node.scale is not None else [1, 1, 1], np.float64)
        tr = np.asarray(node.translation if node.translation is not None else [0, 0, 0], np.float64)
        base = (base * sc + tr).astype(np.float32)
        targets = (targets * sc + tr).astype(np.float32)
    times = np.zeros(0, np.float32)
    for anim in gltf.animations or []:
        for ch in anim.channels:
            if ch.target is not None and ch.target.path == "weights":
                times = decode_accessor(gltf, blob, anim.samplers[ch.sampler].input).astype(np.float32)
                break
        if len(times):
            break
    return base, targets, faces, times


# ----------------------------------------------------------------------------- textured flipbook
def write_textured_glb(path, frames, faces, uv, textures, fps: float = 25, normals: bool = True,
                       name: str = "animateme", quantize: bool = False) -> Path:
    """Write a textured animation as a .glb "flipbook": per frame its own mesh and texture.

    frames float [K,N,3] metres; faces int [F,3]; uv float [N,2] in [0,1] (v up, OBJ convention;
    written as glTF TEXCOORD_0 = (u, 1 - v)); textures uint8 [K,H,W,3] (one per frame) or
    [H,W,3] (shared). Layout: one buffer; shared ``indices`` and ``TEXCOORD_0`` accessors; K
    meshes (POSITION and optional smooth NORMAL of frame k, material k whose
    ``baseColorTexture`` is the embedded PNG of frame k), K nodes under a root node, and one
    animation whose STEP ``scale`` channels show node k (scale 1) during [k/fps, (k+1)/fps) and
    hide the others (scale 0) -- every glTF viewer plays it; texture changes (wrinkles, mouth
    interior) are animated along with the geometry. Normals are unit length everywhere (also on
    the mouth fill's zero-area triangles at rest). quantize: KHR_mesh_quantization -- positions
    int16 on one grid (each frame node's child node holds the grid's scale/translation), normals
    normalised int8, TEXCOORD_0 normalised uint16. Written atomically; returns the path.
    """
    import pygltflib as g

    from .meshes import _png_bytes

    path = Path(path)
    fr, f = _check_inputs(frames, faces)
    k, n, _ = fr.shape
    fps = _check_fps(fps)
    t = np.asarray(uv, dtype=np.float64)
    if t.shape != (n, 2) or not np.all(np.isfinite(t)):
        raise AnimateMeError(f"uv: expected finite float [{n},2], found shape {list(t.shape)}")
    tex = np.asarray(textures)
    shared = tex.ndim == 3
    if shared:
        tex = tex[None]
    if tex.ndim != 4 or tex.shape[-1] != 3 or tex.shape[0] not in (1, k):
        raise AnimateMeError(f"textures: expected [K,H,W,3] with K={k} or one [H,W,3], found shape "
                             f"{list(np.shape(textures))}")

    buf = _Buffer()
    add, view = buf.add, buf.view

    idx = add(f.reshape(-1).astype(np.uint32), "SCALAR", g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER, True)
    tc = np.stack([t[:, 0], 1.0 - t[:, 1]], 1).astype(np.float32)
    if quantize:
        tc_q = np.rint(np.clip(tc, 0, 1) * 65535.0).astype(np.uint16)
        tc_acc = buf.add(tc_q, "VEC2", g.UNSIGNED_SHORT, g.ARRAY_BUFFER, False)
        buf.accessors[tc_acc].normalized = True
        lo, hi = fr.min(axis=(0, 1)).astype(np.float64), fr.max(axis=(0, 1)).astype(np.float64)
        centre = (lo + hi) / 2
        step = max(float((hi - lo).max()) / 2, 1e-9) / 32766.0
        grid_node = {"translation": [float(x) for x in centre], "scale": [step] * 3}
    else:
        tc_acc = add(tc, "VEC2", g.FLOAT, g.ARRAY_BUFFER, False)
    images, textures_g, materials, meshes, nodes = [], [], [], [], []
    for i in range(tex.shape[0]):
        images.append(g.Image(bufferView=view(_png_bytes(tex[i])), mimeType="image/png", name=f"texture_{i:03d}"))
        textures_g.append(g.Texture(sampler=0, source=i))
        materials.append(g.Material(
            name=f"skin_{i:03d}",
            pbrMetallicRoughness=g.PbrMetallicRoughness(baseColorTexture=g.TextureInfo(index=i),
                                                        metallicFactor=0.0, roughnessFactor=0.6),
            doubleSided=False))
    grid_nodes = []
    for i in range(k):
        if quantize:
            q = np.rint((fr[i].astype(np.float64) - centre) / step).astype(np.int16)
            attrs = g.Attributes(POSITION=buf.add_vec3_int(q, np.int16, g.SHORT, False, True), TEXCOORD_0=tc_acc)
            if normals:
                qn = np.rint(_vertex_normals(fr[i], f) * 127.0).astype(np.int8)
                attrs.NORMAL = buf.add_vec3_int(qn, np.int8, g.BYTE, True, False)
        else:
            attrs = g.Attributes(POSITION=add(fr[i], "VEC3", g.FLOAT, g.ARRAY_BUFFER, True), TEXCOORD_0=tc_acc)
            if normals:
                attrs.NORMAL = add(_vertex_normals(fr[i], f), "VEC3", g.FLOAT, g.ARRAY_BUFFER, False)
        prim = g.Primitive(attributes=attrs, indices=idx, material=0 if shared else i, mode=g.TRIANGLES)
        meshes.append(g.Mesh(name=f"frame_{i:03d}", primitives=[prim]))
        shown = [1.0, 1.0, 1.0] if i == 0 else [0.0, 0.0, 0.0]
        if quantize:   # frame node (animated scale) -> grid node (dequantisation) -> mesh
            nodes.append(g.Node(name=f"frame_{i:03d}", scale=shown, children=[k + 1 + i]))
            grid_nodes.append(g.Node(mesh=i, name=f"frame_{i:03d}_mesh", **grid_node))
        else:
            nodes.append(g.Node(mesh=i, name=f"frame_{i:03d}", scale=shown))
    root = g.Node(name=name, children=list(range(1, k + 1)))
    times = (np.arange(k, dtype=np.float64) / fps).astype(np.float32)
    t_acc = add(times, "SCALAR", g.FLOAT, None, True)
    samplers, channels = [], []
    for i in range(k):
        sc = np.zeros((k, 3), np.float32)
        sc[i] = 1.0
        samplers.append(g.AnimationSampler(input=t_acc, output=add(sc, "VEC3", g.FLOAT, None, False),
                                           interpolation="STEP"))
        channels.append(g.AnimationChannel(sampler=i, target=g.AnimationChannelTarget(node=i + 1, path="scale")))
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="animateme"),
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[root] + nodes + grid_nodes,
        meshes=meshes,
        materials=materials,
        textures=textures_g,
        images=images,
        samplers=[g.Sampler(magFilter=9729, minFilter=9729, wrapS=33071, wrapT=33071)],
        animations=[g.Animation(name="expression", samplers=samplers, channels=channels)],
        extras={"fps": fps, "frames": k, "vertices": n, "faces": int(len(f)), "kind": "textured-flipbook",
                "quantized": bool(quantize)},
    )
    if quantize:
        gltf.extensionsUsed = ["KHR_mesh_quantization"]
        gltf.extensionsRequired = ["KHR_mesh_quantization"]
    return buf.save(gltf, path)


def read_textured_glb(path) -> dict:
    """Decode a .glb written by :func:`write_textured_glb`.

    Returns dict(frames float32 [K,N,3], faces int64 [F,3], uv float32 [N,2] (v up),
    textures uint8 [K,H,W,3] (the texture each frame's material shows), times float32 [K]).
    """
    import io

    from PIL import Image

    gltf, blob = _load_glb(path)
    if not gltf.meshes or blob is None:
        raise AnimateMeError(f"{path}: expected meshes with a binary buffer, found none")
    imgs = []
    for im in gltf.images or []:
        bv = gltf.bufferViews[im.bufferView]
        raw = blob[(bv.byteOffset or 0):(bv.byteOffset or 0) + bv.byteLength]
        with Image.open(io.BytesIO(raw)) as pim:
            imgs.append(np.asarray(pim.convert("RGB"), np.uint8).copy())
    frames, texs = [], []
    faces = uv = None
    quantized = isinstance(gltf.extras, dict) and bool(gltf.extras.get("quantized"))
    mesh_node = {nd.mesh: nd for nd in gltf.nodes or [] if nd.mesh is not None}
    for mi, m in enumerate(gltf.meshes):
        prim = m.primitives[0]
        pos = decode_accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
        nd = mesh_node.get(mi)
        if quantized and nd is not None:   # the grid node's dequantisation
            pos = pos * np.asarray(nd.scale or [1, 1, 1]) + np.asarray(nd.translation or [0, 0, 0])
        frames.append(pos.astype(np.float32))
        if faces is None:
            faces = decode_accessor(gltf, blob, prim.indices).astype(np.int64).reshape(-1, 3)
            tc = decode_accessor(gltf, blob, prim.attributes.TEXCOORD_0).astype(np.float32)
            uv = np.stack([tc[:, 0], 1.0 - tc[:, 1]], 1)
        mat = gltf.materials[prim.material]
        src = gltf.textures[mat.pbrMetallicRoughness.baseColorTexture.index].source
        texs.append(imgs[src])
    times = np.zeros(0, np.float32)
    if gltf.animations:
        times = decode_accessor(gltf, blob, gltf.animations[0].samplers[0].input).astype(np.float32)
    return {"frames": np.stack(frames), "faces": faces, "uv": uv, "textures": np.stack(texs), "times": times}
