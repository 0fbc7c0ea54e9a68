// FLAME parameters -> a diffhead GLB's morph weights and joint transforms, the formula of
// docs/engines.md, in plain JavaScript on three.js objects (no FLAME code, no torch).
//
// The file (armature node extras.diffhead_rig, version 2): joints root neck jaw left_eye right_eye
// with identity rest rotation and rest translation J0_j - J0_parent; "rest_joints" J0 (5 x 3),
// "joint_expression_basis" (E x 5 x 3, row-major (e, j, xyz)): how the expression moves each joint.
// Every signed channel is a pair of morph targets, NAME_pos (+S times its direction) and NAME_neg
// (-S times it), so that every weight is in [0, 1]; S: "expression_morph_scales" (E), "pose_morph_scale".
// Per frame, for expression psi (E), axis-angle pose (5 x 3) and a root translation t:
//   morph  Exp%03d_pos / _neg = max(+-psi_e / S_e, 0)  (in [0, 1] within +-S_e)
//   morph  Pose%02d_pos / _neg = max(+-vec(R_j - I) / S_pose, 0) for neck, jaw, left_eye,
//          right_eye (4 x 9, row-major)
// (version 1 files: one signed target per channel, weight = the value itself.)
//   bone_j.quaternion = quaternion(pose_j)
//   bone_j.position = (J0_j - J0_parent) + (I - R_j) dJ_j(psi),  dJ_j(psi) = sum_e psi_e basis[e, j]
//   root:  J0_root + (I - R_root) dJ_root(psi) + t
// A file without the extras (exports by an older diffhead) is driven with its own rest transforms and
// dJ = 0: the joints stay at their neutral place (rig.hasRig false; the page says so).

import { Matrix4, Quaternion, Vector3 } from 'three';

export const JOINTS = ['root', 'neck', 'jaw', 'left_eye', 'right_eye'];
export const PARENTS = [-1, 0, 1, 1, 1];

/** Rodrigues: axis-angle r (3) -> row-major 3 x 3 (Array of 9), as diffhead_formats.bundle does. */
export function axisAngleToMatrix(r) {
  const [x, y, z] = r;
  const t2 = x * x + y * y + z * z;
  const small = t2 < 1e-8;
  const t = Math.sqrt(t2);
  const a = small ? 1 - t2 / 6 : Math.sin(t) / t;
  const b = small ? 0.5 - t2 / 24 : (1 - Math.cos(t)) / t2;
  const K = [0, -z, y, z, 0, -x, -y, x, 0];
  const R = new Array(9);
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) {
      let kk = 0;
      for (let k = 0; k < 3; k++) kk += K[3 * i + k] * K[3 * k + j];
      R[3 * i + j] = (i === j ? 1 : 0) + a * K[3 * i + j] + b * kk;
    }
  }
  return R;
}

/** Axis-angle r (3) -> unit quaternion (three's x, y, z, w), exact near zero. */
export function quaternionFromAxisAngle(r, target = new Quaternion()) {
  const t2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
  const t = Math.sqrt(t2);
  const s = t2 < 1e-8 ? 0.5 - t2 / 48 : Math.sin(t / 2) / t; // sin(t/2) / t
  return target.set(s * r[0], s * r[1], s * r[2], Math.cos(t / 2));
}

/** dJ (5 x 3, flat 15) = sum_e psi_e basis[e, j, :]; basis flat E*15, psi (E). */
export function jointOffsets(basis, psi) {
  const dJ = new Float64Array(15);
  if (!basis) return dJ;
  for (let e = 0; e < psi.length; e++) {
    const w = psi[e];
    if (w === 0) continue;
    for (let k = 0; k < 15; k++) dJ[k] += w * basis[15 * e + k];
  }
  return dJ;
}

function findRigExtras(root) {
  let found = null;
  root.traverse((o) => {
    if (!found && o.userData && o.userData.diffhead_rig) found = { node: o, rig: o.userData.diffhead_rig };
  });
  return found;
}

function checkRig(rig) {
  const E = rig.expression_count;
  const problems = [];
  if (rig.version !== 1 && rig.version !== 2) problems.push(`version ${rig.version} (this page reads versions 1 and 2)`);
  if (rig.version === 2) {
    if (rig.morph_layout !== 'signed_pairs') problems.push(`morph_layout ${rig.morph_layout}`);
    if (!Array.isArray(rig.expression_morph_scales) || rig.expression_morph_scales.length !== E)
      problems.push(`expression_morph_scales has ${rig.expression_morph_scales?.length} values, expected ${E}`);
    if (!(rig.pose_morph_scale > 0)) problems.push(`pose_morph_scale ${rig.pose_morph_scale}`);
  }
  if (JSON.stringify(rig.joints) !== JSON.stringify(JOINTS)) problems.push(`joints ${JSON.stringify(rig.joints)}`);
  if (JSON.stringify(rig.parents) !== JSON.stringify(PARENTS)) problems.push(`parents ${JSON.stringify(rig.parents)}`);
  if (!Array.isArray(rig.rest_joints) || rig.rest_joints.length !== 15) problems.push('rest_joints is not 5 x 3');
  if (!Number.isInteger(E) || E < 0) problems.push(`expression_count ${E}`);
  else if (!Array.isArray(rig.joint_expression_basis) || rig.joint_expression_basis.length !== E * 15)
    problems.push(`joint_expression_basis has ${rig.joint_expression_basis?.length} values, expected ${E} x 5 x 3`);
  if (problems.length) throw new Error(`the GLB's diffhead_rig extras are not what this page reads: ${problems.join('; ')}`);
}

/**
 * What the formula needs from a loaded glTF scene: the five bones, every skinned mesh with its
 * morph target indices, and the rig description (the file's extras, or its rest pose).
 */
export function readRig(scene) {
  scene.updateMatrixWorld(true);
  const meshes = [];
  scene.traverse((o) => { if (o.isSkinnedMesh) meshes.push(o); });
  if (!meshes.length) throw new Error('the GLB has no skinned mesh: is it a diffhead export?');
  const byName = new Map(meshes[0].skeleton.bones.map((b) => [b.name, b]));
  const missing = JOINTS.filter((n) => !byName.has(n));
  if (missing.length) throw new Error(`the GLB's skeleton has no joint ${missing.join(', ')} (found ${[...byName.keys()].join(', ')})`);
  const bones = JOINTS.map((n) => byName.get(n));
  const extras = findRigExtras(scene);
  // a file with the extras: identity rest rotations by contract (an animated file's nodes hold
  // frame 0's pose, not the rest); an older file: its own rest rotations (its root's -90 degrees
  // about X undoes the armature's +90)
  const restQuaternions = bones.map((b) => (extras ? new Quaternion() : b.quaternion.clone()));
  const restPositions = bones.map((b) => b.position.clone());
  const rig = { meshes, bones, restQuaternions, hasRig: !!extras, expPrefix: 'Exp', posePrefix: 'Pose' };
  if (extras) {
    const r = extras.rig;
    checkRig(r);
    rig.expressionCount = r.expression_count;
    // what each component does, where the head model named them (the stand-in's)
    rig.expressionNames = Array.isArray(r.expression_names) ? r.expression_names.map(String) : null;
    rig.basis = Float64Array.from(r.joint_expression_basis);
    rig.restJoints = Float64Array.from(r.rest_joints);
    rig.expPrefix = r.expression_morph_prefix || 'Exp';
    rig.posePrefix = r.pose_morph_prefix || 'Pose';
    if (r.morph_layout === 'signed_pairs') {
      rig.suffixes = r.morph_suffixes || ['_pos', '_neg'];
      rig.expressionScales = Float64Array.from(r.expression_morph_scales);
      rig.poseScale = r.pose_morph_scale;
    }
    rig.restLocal = JOINTS.map((_, j) => {
      const p = PARENTS[j];
      return new Vector3(...[0, 1, 2].map((c) => rig.restJoints[3 * j + c] - (p < 0 ? 0 : rig.restJoints[3 * p + c])));
    });
    // a static file's own rest translations should be these (a check the page reports, not a rule
    // it relies on; an animated file's nodes hold frame 0)
    rig.restMismatch = Math.max(...rig.restLocal.map((v, j) => v.distanceTo(restPositions[j])));
  } else {
    const names = Object.keys(meshes[0].morphTargetDictionary || {});
    if (names.some((k) => k.endsWith('_pos'))) {
      // signed pairs without the description: the layout's default names and a static export's scales
      rig.suffixes = ['_pos', '_neg'];
      rig.poseScale = 2;
    }
    rig.expressionCount = names.filter((k) => k.startsWith('Exp') && (!rig.suffixes || k.endsWith('_pos'))).length;
    if (rig.suffixes) rig.expressionScales = new Float64Array(rig.expressionCount).fill(3);
    rig.basis = null;
    rig.restLocal = restPositions;
    rig.restMismatch = 0;
  }
  // per channel [index] (a signed target) or [positive, negative] (a pair); -1 where absent
  const [pos, neg] = rig.suffixes || [];
  const indices = (dict, name) => (rig.suffixes ? [dict[name + pos] ?? -1, dict[name + neg] ?? -1] : [dict[name] ?? -1]);
  rig.morphs = meshes.map((m) => {
    const dict = m.morphTargetDictionary || {};
    const name3 = (e) => `${rig.expPrefix}${String(e).padStart(3, '0')}`;
    const name2 = (p) => `${rig.posePrefix}${String(p).padStart(2, '0')}`;
    return {
      expression: Array.from({ length: rig.expressionCount }, (_, e) => indices(dict, name3(e))),
      pose: Array.from({ length: 36 }, (_, p) => indices(dict, name2(p))),
    };
  });
  return rig;
}

/**
 * Set a channel's weights: a pair gets max(+-value / scale, 0), a signed target the value. Within
 * +-scale (the file's own clip always) each weight is in [0, 1]; three.js does not clamp, so a
 * live value beyond the scale still plays exactly here (an engine that clamps stops at the scale).
 */
function setChannel(weights, index, value, scale) {
  if (index.length === 1) {
    if (index[0] >= 0) weights[index[0]] = value;
    return;
  }
  const x = value / scale;
  if (index[0] >= 0) weights[index[0]] = Math.max(x, 0);
  if (index[1] >= 0) weights[index[1]] = Math.max(-x, 0);
}

/** A channel's value from its weights (the inverse of setChannel within the scale). */
function readChannel(weights, index, scale) {
  const w = (i) => (i >= 0 ? weights[i] : 0);
  return index.length === 1 ? w(index[0]) : scale * (w(index[0]) - w(index[1]));
}

function numbers(values, length, what) {
  const out = new Float64Array(length);
  if (values == null) return out;
  if (values.length > length) throw new Error(`${what}: ${values.length} values given, the rig takes ${length}`);
  for (let i = 0; i < values.length; i++) {
    const v = Number(values[i]);
    if (!Number.isFinite(v)) throw new Error(`${what}[${i}] is ${values[i]}: expected a finite number`);
    out[i] = v;
  }
  return out;
}

const _q = new Quaternion();
const _m = new Matrix4();
const _t = new Vector3();

/**
 * Drive the rig: expression psi (<= E values, the rest 0), pose (15: root neck jaw left_eye
 * right_eye axis-angle, radians), translation (3, metres, FLAME's frame). Updates world matrices.
 */
export function applyFlame(rig, { expression = null, pose = null, translation = null } = {}) {
  const psi = numbers(expression, rig.expressionCount, 'expression');
  const theta = numbers(pose, 15, 'pose');
  const trans = numbers(translation, 3, 'translation');
  const R = JOINTS.map((_, j) => axisAngleToMatrix([theta[3 * j], theta[3 * j + 1], theta[3 * j + 2]]));
  rig.meshes.forEach((mesh, k) => {
    const w = mesh.morphTargetInfluences;
    const { expression: ei, pose: pi } = rig.morphs[k];
    ei.forEach((index, e) => setChannel(w, index, psi[e], rig.expressionScales?.[e]));
    for (let j = 1; j < 5; j++) {
      for (let c = 0; c < 9; c++) {
        setChannel(w, pi[9 * (j - 1) + c], R[j][c] - (c % 4 === 0 ? 1 : 0), rig.poseScale);
      }
    }
  });
  const dJ = jointOffsets(rig.basis, psi);
  rig.bones.forEach((bone, j) => {
    bone.quaternion.copy(rig.restQuaternions[j]).multiply(quaternionFromAxisAngle(theta.subarray(3 * j, 3 * j + 3), _q));
    const Rj = R[j];
    const d = [dJ[3 * j], dJ[3 * j + 1], dJ[3 * j + 2]];
    const shift = [0, 1, 2].map((r) => d[r] - (Rj[3 * r] * d[0] + Rj[3 * r + 1] * d[1] + Rj[3 * r + 2] * d[2]));
    bone.position.copy(rig.restLocal[j]).add(_t.set(...shift));
  });
  if (trans.some((v) => v !== 0)) {
    // FLAME's translation is in the file's world frame (the armature's identity in a current export)
    const parent = rig.bones[0].parent;
    _m.copy(parent ? parent.matrixWorld : new Matrix4()).setPosition(0, 0, 0).invert();
    rig.bones[0].position.add(_t.set(trans[0], trans[1], trans[2]).applyMatrix4(_m));
  }
  rig.bones[0].parent?.updateMatrixWorld(true);
  for (const mesh of rig.meshes) mesh.updateMatrixWorld(true);
}

/** World-space positions of every skinned mesh's vertices, meshes in scene order: Float32Array (3N). */
export function worldVertices(rig) {
  const total = rig.meshes.reduce((n, m) => n + m.geometry.attributes.position.count, 0);
  const out = new Float32Array(3 * total);
  const v = new Vector3();
  let o = 0;
  for (const mesh of rig.meshes) {
    mesh.updateMatrixWorld(true);
    mesh.skeleton.update();
    const n = mesh.geometry.attributes.position.count;
    for (let i = 0; i < n; i++) {
      mesh.getVertexPosition(i, v).applyMatrix4(mesh.matrixWorld);
      out[o++] = v.x; out[o++] = v.y; out[o++] = v.z;
    }
  }
  return out;
}

/** Unit quaternion (three's) -> axis-angle (3), the inverse of quaternionFromAxisAngle (angle in [0, pi]). */
export function axisAngleFromQuaternion(q) {
  const sign = q.w < 0 ? -1 : 1; // q and -q are one rotation: the angle within pi
  const [x, y, z, w] = [sign * q.x, sign * q.y, sign * q.z, sign * q.w];
  const s = Math.sqrt(x * x + y * y + z * z);
  if (s < 1e-12) return [2 * x, 2 * y, 2 * z];
  const angle = 2 * Math.atan2(s, w);
  return [(x / s) * angle, (y / s) * angle, (z / s) * angle];
}

/**
 * What the rig shows, as FLAME parameters: the expression from the first mesh's Exp morph
 * weights and each joint's axis-angle from its bone's rotation over its rest (what an
 * AnimationMixer clip sets); {expression (E), pose (15)}.
 */
export function readFlame(rig) {
  const weights = rig.meshes[0].morphTargetInfluences || [];
  const expression = rig.morphs[0].expression.map((index, e) => readChannel(weights, index, rig.expressionScales?.[e]));
  const pose = [];
  rig.bones.forEach((bone, j) => {
    pose.push(...axisAngleFromQuaternion(_q.copy(rig.restQuaternions[j]).invert().multiply(bone.quaternion)));
  });
  return { expression, pose };
}
