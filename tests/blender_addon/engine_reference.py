"""Independent references for the export tests: a small GLB reader (numpy), an engine that
drives the file by the formula of ``docs/engines.md`` (what three.js does, written here again
from the document, not imported from the add-on), ``smplx.lbs`` on a bundle's arrays, and a
bundle of the real FLAME topology."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

_COMPONENTS = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(path) -> tuple[dict, bytes]:
    """``(JSON, BIN chunk)`` of a GLB file."""
    data = Path(path).read_bytes()
    assert data[:4] == b"glTF" and struct.unpack_from("<I", data, 8)[0] == len(data)
    json_length, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A
    gltf = json.loads(data[20 : 20 + json_length])
    pos = 20 + json_length
    binary = b""
    if pos < len(data):
        bin_length, kind = struct.unpack_from("<II", data, pos)
        assert kind == 0x004E4942
        binary = data[pos + 8 : pos + 8 + bin_length]
    return gltf, binary


def _view(gltf, binary, view_index, offset, dtype, count, width):
    view = gltf["bufferViews"][view_index]
    start = view.get("byteOffset", 0) + offset
    item = np.dtype(dtype).itemsize * width
    stride = view.get("byteStride", item)
    raw = np.frombuffer(
        binary, np.uint8, count=(count - 1) * stride + item if count else 0, offset=start
    )
    rows = (
        np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1))
        if count
        else raw.reshape(0, item)
    )
    return np.ascontiguousarray(rows).view(dtype).reshape(count, width)


def accessor(gltf, binary, index) -> np.ndarray:
    """An accessor's values as float64 ``(count, width)`` (normalised integers scaled, sparse applied)."""
    a = gltf["accessors"][index]
    dtype, width, count = _COMPONENTS[a["componentType"]], _WIDTH[a["type"]], a["count"]
    if "bufferView" in a:
        values = _view(
            gltf, binary, a["bufferView"], a.get("byteOffset", 0), dtype, count, width
        ).astype(np.float64)
    else:
        values = np.zeros((count, width))
    if a.get("normalized"):
        values /= np.iinfo(dtype).max
    sparse = a.get("sparse")
    if sparse:
        n = sparse["count"]
        idx = sparse["indices"]
        rows = _view(
            gltf,
            binary,
            idx["bufferView"],
            idx.get("byteOffset", 0),
            _COMPONENTS[idx["componentType"]],
            n,
            1,
        )
        val = sparse["values"]
        values[rows[:, 0].astype(np.int64)] = _view(
            gltf, binary, val["bufferView"], val.get("byteOffset", 0), dtype, n, width
        )
    return values


def quaternion_matrix(q) -> np.ndarray:
    """``(..., 4)`` glTF quaternions ``(x, y, z, w)`` -> ``(..., 3, 3)``."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


def axis_angle_quaternion(r) -> np.ndarray:
    """``(..., 3)`` axis-angles -> ``(..., 4)`` glTF quaternions ``(x, y, z, w)``."""
    r = np.asarray(r, np.float64)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    axis = r / np.where(angle < 1e-12, 1.0, angle)
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], -1)


def node_matrix(node) -> np.ndarray:
    """A glTF node's local 4x4 (TRS or matrix)."""
    if "matrix" in node:
        return np.array(node["matrix"], np.float64).reshape(4, 4).T
    M = np.eye(4)
    M[:3, :3] = quaternion_matrix(node.get("rotation", [0, 0, 0, 1])) * np.array(
        node.get("scale", [1, 1, 1])
    )
    M[:3, 3] = node.get("translation", [0, 0, 0])
    return M


class GlbEngine:
    """A skinned GLB as an engine holds it: the mesh's vertices, morph targets, joints and
    weights, the nodes; :meth:`drive` sets the morph weights and joint transforms by the
    documented formula and skins the mesh (glTF's rule: joint world @ inverse bind matrix)."""

    def __init__(self, path):
        gltf, binary = read_glb(path)
        self.gltf = gltf
        (mesh,) = gltf["meshes"]
        (primitive,) = mesh["primitives"]
        attributes = primitive["attributes"]
        self.positions = accessor(gltf, binary, attributes["POSITION"])
        self.joint_index = accessor(gltf, binary, attributes["JOINTS_0"]).astype(np.int64)
        self.weights = accessor(gltf, binary, attributes["WEIGHTS_0"])
        self.target_names = mesh["extras"]["targetNames"]
        self.targets = np.stack(
            [accessor(gltf, binary, t["POSITION"]) for t in primitive["targets"]]
        )
        self.default_weights = np.array(mesh.get("weights", [0.0] * len(self.targets)))
        (skin,) = gltf["skins"]
        self.skin_joints = skin["joints"]
        self.inverse_bind = (
            accessor(gltf, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        )
        self.nodes = gltf["nodes"]
        self.parent = {c: i for i, n in enumerate(self.nodes) for c in n.get("children", [])}
        self.by_name = {n.get("name"): i for i, n in enumerate(self.nodes)}
        self.mesh_node = next(i for i, n in enumerate(self.nodes) if "mesh" in n)
        self.rig_node = next(
            i for i, n in enumerate(self.nodes) if "diffhead_rig" in (n.get("extras") or {})
        )
        self.rig = self.nodes[self.rig_node]["extras"]["diffhead_rig"]
        self.binary = binary

    def world(self, local: dict[int, np.ndarray], i: int) -> np.ndarray:
        M = local.get(i, node_matrix(self.nodes[i]))
        return M if i not in self.parent else self.world(local, self.parent[i]) @ M

    def skin(self, local: dict[int, np.ndarray], morph_weights: np.ndarray) -> np.ndarray:
        """World vertices ``(V, 3)`` for node local matrices ``local`` (the others as in the file)."""
        v = self.positions + np.einsum("k,kvc->vc", morph_weights, self.targets)
        joints = np.stack(
            [self.world(local, j) @ self.inverse_bind[k] for k, j in enumerate(self.skin_joints)]
        )
        T = np.einsum("vi,virc->vrc", self.weights, joints[self.joint_index])
        # glTF ignores the skinned mesh node's own transform: the joints place it
        return np.einsum("vrc,vc->vr", T[:, :3, :3], v) + T[:, :3, 3]

    def frame(self, expression, pose):
        """The documented per-frame values: ``(morph weights (K,), {node: local 4x4})``."""
        rig = self.rig
        names, parents = rig["joints"], rig["parents"]
        J = len(names)
        rest = np.array(rig["rest_joints"]).reshape(J, 3)
        basis = np.array(rig["joint_expression_basis"]).reshape(rig["expression_count"], J, 3)
        psi = np.zeros(rig["expression_count"])
        psi[: len(expression)] = expression
        q = axis_angle_quaternion(np.asarray(pose, np.float64).reshape(J, 3))
        R = quaternion_matrix(q)
        # every signed channel is a pair NAME_pos / NAME_neg of +-S times its direction:
        # weight = max(+-value / S, 0) (docs/engines.md)
        assert rig["morph_layout"] == "signed_pairs"
        positive, negative = rig["morph_suffixes"]
        scales, pose_scale = rig["expression_morph_scales"], rig["pose_morph_scale"]
        weights = np.zeros(len(self.target_names))
        for k, name in enumerate(self.target_names):
            sign = 1.0 if name.endswith(positive) else -1.0
            channel = name[: -len(positive if sign > 0 else negative)]
            if channel.startswith(rig["expression_morph_prefix"]):
                e = int(channel[len(rig["expression_morph_prefix"]) :])
                value, scale = psi[e], scales[e]
            else:
                p = int(channel[len(rig["pose_morph_prefix"]) :])
                value, scale = (R[1 + p // 9] - np.eye(3)).reshape(-1)[p % 9], pose_scale
            weights[k] = max(sign * value / scale, 0.0)
        local = {}
        for j, name in enumerate(names):
            dJ = psi @ basis[:, j]
            M = np.eye(4)
            M[:3, :3] = R[j]
            M[:3, 3] = (
                rest[j] - (rest[parents[j]] if parents[j] >= 0 else 0) + (np.eye(3) - R[j]) @ dJ
            )
            local[self.by_name[name]] = M
        return weights, local

    def drive(self, expression, pose) -> np.ndarray:
        weights, local = self.frame(expression, pose)
        return self.skin(local, weights)

    def animation_frame(self, time: float) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """The file's own animation at ``time`` seconds (its samplers interpolated linearly, held
        after their last key, as an engine playing the clip does): ``(weights, {node: local})``."""
        (animation,) = self.gltf["animations"]
        trs = {}
        weights = self.default_weights.copy()
        for channel in animation["channels"]:
            sampler = animation["samplers"][channel["sampler"]]
            assert sampler.get("interpolation", "LINEAR") in ("LINEAR", "STEP")
            times = accessor(self.gltf, self.binary, sampler["input"])[:, 0]
            output = accessor(self.gltf, self.binary, sampler["output"])
            node, path = channel["target"]["node"], channel["target"]["path"]
            if path == "weights":
                output = output.reshape(len(times), -1)
            k = int(np.clip(np.searchsorted(times, time - 1e-6), 0, len(times) - 1))
            if abs(times[k] - time) < 1e-6 or k == 0 or time > times[-1]:
                value = output[k]
            else:
                a = (time - times[k - 1]) / (times[k] - times[k - 1])
                value = (1 - a) * output[k - 1] + a * output[
                    k
                ]  # (a quaternion re-normalised below)
            if path == "weights":
                weights = value
            else:
                trs.setdefault(node, dict(self.nodes[node]))[path] = list(value)
        return weights, {node: node_matrix(values) for node, values in trs.items()}


def smplx_vertices(rig: dict, expression, pose) -> np.ndarray:
    """``smplx.lbs.lbs`` on a bundle's arrays: ``expression (B, E')``, ``pose (B, 5, 3)`` -> ``(B, V, 3)``."""
    import smplx.lbs
    import torch

    t = {
        k: torch.as_tensor(v.astype(np.float64) if v.dtype.kind == "f" else v)
        for k, v in rig.items()
    }
    V, E = t["v_template"].shape[0], t["shapedirs"].shape[2]
    expression = np.atleast_2d(np.asarray(expression, np.float64))
    psi = np.zeros((len(expression), E))
    psi[:, : expression.shape[1]] = expression
    parents = t["kintree_table"][0].clone()
    parents[0] = -1
    with torch.no_grad():
        verts, _ = smplx.lbs.lbs(
            torch.as_tensor(psi),
            torch.as_tensor(np.asarray(pose, np.float64).reshape(len(psi), -1)),
            t["v_template"],
            t["shapedirs"],
            t["posedirs"].reshape(V * 3, -1).T,
            t["J_regressor"],
            parents,
            t["weights"],
        )
    return verts.numpy()


def head_rig(arrays) -> dict:
    """HeadArrays as a bundle's rig arrays (no identity shape: the template is the head)."""
    return {
        "v_template": arrays.v_template,
        "f": arrays.faces,
        "shapedirs": arrays.exprdirs,
        "posedirs": arrays.posedirs,
        "J_regressor": arrays.J_regressor,
        "weights": arrays.weights,
        "kintree_table": np.stack([arrays.parents, np.arange(len(arrays.parents))]),
        "vt": arrays.uv_coords,
        "ft": arrays.uv_faces,
    }


def write_head_arrays_bundle(arrays, folder, landmarks=None) -> Path:
    """A bundle of HeadArrays (:func:`head_rig`), a grey texture; ``landmarks``, a
    LandmarkEmbedding on its vertices, goes into ``avatar.json``."""
    from optimizer.bundle.writer import landmarks_entry, write_bundle

    meta = {
        "prompt": "real topology",
        "generator": "tests",
        "joint_names": list(arrays.joint_names),
    }
    if landmarks is not None:
        meta["landmarks"] = landmarks_entry(landmarks)
    return write_bundle(folder, meta, head_rig(arrays), np.full((32, 32, 3), 160, np.uint8), None)


def glb_carried_weights(weights, limit: int = 4, floor: float = 1e-4) -> np.ndarray:
    """``(V, J)`` skin weights as Blender's glTF exporter writes them (documented in
    docs/engines.md): each vertex's ``limit`` largest weights above ``floor``, renormalised."""
    w = np.asarray(weights, np.float64).copy()
    w[w <= floor] = 0.0
    order = np.argsort(-w, axis=1)
    w[np.arange(len(w))[:, None], order[:, limit:]] = 0.0
    return w / w.sum(1, keepdims=True)
