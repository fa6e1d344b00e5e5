// The live viewer: one WebSocket session at a time with the server that served this
// page, frames drawn with three.js (vendored: three.module.min.js, MIT,
// THREE-LICENSE.txt) as a mannequin (a body of capsules bound to the served skeleton's
// bones, built from ready.skeleton; the face drawn on its head) or as a stick figure.
// Frames are asked for in the skeleton's authored coordinates (cm, Y up, right-handed,
// like three.js) and drawn in metres.
import * as THREE from "./three.module.min.js";
import { GLTFLoader, VRMLoaderPlugin, VRMUtils } from "./vrm.bundle.min.js";

const state = {
  session: null, // "clip" | "microphone" | "file"
  frames: 0,
  dropped: 0,
  errors: [],
  latenciesMs: [],
  arrivals: [],
  handPathM: 0, // how far the right hand has travelled: motion that follows the audio moves it
  ready: null,
  face: null, // the last frame's mouth aperture, blink, rounding and spread (sessions with a face)
  figure: "mannequin", // what is drawn: "mannequin", "stick" or "both"
  view: "full", // the camera's framing: "full" body or "upper" body
  bodyParts: 0, // the mannequin's shapes (capsules, head, hands, feet)
  headOnScreen: null, // whether the last frame's head is inside the picture
  avatar: null, // a loaded VRM: {name, bones (humanoid bones driven), expressions}
};
window.viewerState = state; // for tests and the curious

const stage = document.getElementById("stage");
const statsBox = document.getElementById("stats");
const statusBox = document.getElementById("status");

// ------------------------------------------------------------------ the scene

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
stage.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf4f5f7);
const camera = new THREE.PerspectiveCamera(40, 1, 0.05, 50);
camera.position.set(0, 1.05, 2.9);
camera.lookAt(0, 0.92, 0);
scene.add(new THREE.GridHelper(4, 16, 0x9aa3ad, 0xc9ced4));
scene.add(new THREE.HemisphereLight(0xffffff, 0x8d8d8d, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(1.5, 3, 2.5);
scene.add(sun);
const boneGeometry = new THREE.BufferGeometry();
const bones = new THREE.LineSegments(boneGeometry, new THREE.LineBasicMaterial({ color: 0x1f3b73 }));
const jointGeometry = new THREE.BufferGeometry();
const joints = new THREE.Points(jointGeometry, new THREE.PointsMaterial({ color: 0xd0532b, size: 0.035 }));
// The geometry is replaced every frame: never culled by a bounding sphere from an old one.
bones.frustumCulled = false;
joints.frustumCulled = false;
scene.add(bones, joints);

// The face, when the session has one (ready.curves: the Live Link Face app's ARKit
// curves): eyes, brows and a mouth drawn in front of the head, facing the camera.
// The mouth opens with the aperture (JawOpen - MouthClose), narrows when rounded
// (MouthFunnel, MouthPucker) and widens when spread (MouthStretch, MouthSmile); the
// eyes close with the blinks; the brows rise with BrowInnerUp.
const faceMaterial = new THREE.LineBasicMaterial({ color: 0x7a2e1d });
function ring(segments = 24) {
  const points = [];
  for (let i = 0; i < segments; i++) {
    const a = (2 * Math.PI * i) / segments;
    points.push(new THREE.Vector3(Math.cos(a), Math.sin(a), 0));
  }
  return new THREE.LineLoop(new THREE.BufferGeometry().setFromPoints(points), faceMaterial);
}
const face = {
  group: new THREE.Group(),
  mouth: ring(),
  eyes: [ring(16), ring(16)],
  brows: [0, 1].map(() => new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(-1, 0, 0), new THREE.Vector3(1, 0, 0)]), faceMaterial)),
  outline: ring(32),
};
face.outline.scale.set(0.085, 0.11, 1);
face.group.add(face.mouth, face.outline, ...face.eyes, ...face.brows);
face.group.visible = false;
scene.add(face.group);

function drawFace(curves, headPosition) {
  const c = (name) => curves[name] ?? 0;
  const aperture = Math.max(0, c("JawOpen") - c("MouthClose"));
  const rounded = Math.max(c("MouthFunnel"), c("MouthPucker"));
  const spread = (c("MouthStretchLeft") + c("MouthStretchRight") + c("MouthSmileLeft") + c("MouthSmileRight")) / 4;
  face.mouth.scale.set(0.03 * (1 + 0.8 * spread - 0.45 * rounded), 0.002 + 0.045 * aperture, 1);
  face.mouth.position.set(0, -0.055 + 0.01 * c("JawOpen") * -1, 0);
  [c("EyeBlinkLeft"), c("EyeBlinkRight")].forEach((blink, side) => {
    const eye = face.eyes[side];
    eye.scale.set(0.014, 0.001 + 0.009 * (1 - blink), 1);
    eye.position.set(side === 0 ? 0.032 : -0.032, 0.02, 0); // the subject's left is the viewer's right
    eye.position.x += 0.006 * (side === 0 ? c("EyeLookOutLeft") - c("EyeLookInLeft") : c("EyeLookInRight") - c("EyeLookOutRight"));
    eye.position.y += 0.006 * (c(side === 0 ? "EyeLookUpLeft" : "EyeLookUpRight") - c(side === 0 ? "EyeLookDownLeft" : "EyeLookDownRight"));
    const brow = face.brows[side];
    brow.scale.set(0.016, 1, 1);
    brow.position.set(eye.position.x, 0.045 + 0.02 * c("BrowInnerUp"), 0);
  });
  if (face.group.parent === scene) face.group.position.set(headPosition.x, headPosition.y + 0.09, headPosition.z + 0.11);
  face.group.visible = state.figure !== "avatar"; // an avatar shows the face with its own expressions
  state.face = { aperture, blink: c("EyeBlinkLeft"), rounded, spread };
}

function resize() {
  const width = stage.clientWidth, height = stage.clientHeight;
  renderer.setSize(width, height);
  camera.aspect = width / Math.max(1, height);
  camera.updateProjectionMatrix();
}
window.addEventListener("resize", resize);
resize();

let skeleton = null; // {names, parents, hand, head}
let lastHand = null;

// ------------------------------------------------------------------ the mannequin

// One Object3D per served joint, parented as the skeleton is: each frame sets their local
// Location and Rotation and three.js does the forward kinematics. Each bone (a joint to
// its child, at the rest offset) is a capsule carried by the joint it starts at, so it
// turns with that joint; leaves (head, hands, feet) get an end shape of their own. The
// root's link to the hips is the ground point, not a bone (as in the stick figure).
const skin = new THREE.MeshStandardMaterial({ color: 0x8ea4c2, roughness: 0.65, metalness: 0.0 });
const mannequin = { group: new THREE.Group(), joints: [], head: null, headShape: null, faceAt: null, faceTurn: null, framed: false };
scene.add(mannequin.group);

// A capsule's radius (m) by the name of the joint the bone starts at, for the usual
// naming schemes (Bandai's Hips/Spine/Chest, GENEA's b_spine0, Mixamo's Spine1 ...).
const TORSO = /hip|pelvis|spine|chest|torso|waist/i;
function boneRadius(name, length) {
  if (TORSO.test(name)) return Math.min(0.11, Math.max(0.07, 0.6 * length));
  if (/neck/i.test(name)) return 0.045;
  if (/shoulder|clavicle|collar/i.test(name)) return Math.min(0.055, 0.35 * length);
  if (/upleg|upperleg|thigh/i.test(name)) return 0.068;
  if (/leg|knee|calf|shin/i.test(name)) return 0.05;
  if (/upperarm|uparm|arm(?!.*(low|fore))/i.test(name)) return 0.044;
  if (/lowerarm|forearm|elbow/i.test(name)) return 0.036;
  return Math.min(0.05, Math.max(0.02, 0.25 * length));
}

function capsule(radius, from, to, parent) {
  const along = new THREE.Vector3().subVectors(to, from);
  const length = along.length();
  const mesh = new THREE.Mesh(new THREE.CapsuleGeometry(radius, Math.max(0.001, length - radius), 6, 14), skin);
  mesh.position.copy(from).addScaledVector(along, 0.5);
  mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), along.normalize());
  parent.add(mesh);
  state.bodyParts += 1;
  return mesh;
}

function buildMannequin(description) {
  scene.add(face.group); // off the old head before it goes
  mannequin.group.clear();
  Object.assign(mannequin, { head: null, headShape: null, faceAt: null, faceTurn: null });
  state.bodyParts = 0;
  const { names, parents } = description;
  const rest = description.rest_offsets.map((o) => new THREE.Vector3(o[0], o[1], o[2]).multiplyScalar(0.01));
  mannequin.joints = names.map(() => new THREE.Object3D());
  names.forEach((_, j) => (parents[j] < 0 ? mannequin.group : mannequin.joints[parents[j]]).add(mannequin.joints[j]));
  const children = names.map((_, j) => names.map((__, c) => c).filter((c) => parents[c] === j));
  const origin = new THREE.Vector3();
  names.forEach((name, j) => {
    const joint = mannequin.joints[j];
    joint.position.copy(rest[j]);
    if (parents[j] < 0) return; // the root: the ground point
    for (const c of children[j]) {
      const length = rest[c].length();
      if (length > 0.005) capsule(boneRadius(name, length), origin, rest[c], joint);
    }
    if (children[j].length || parents[j] === 0) return;
    // A leaf: its shape continues the bone that reaches it (the rest pose's local axes
    // are the parent's, so that direction is the incoming offset's).
    const onward = rest[j].clone().normalize();
    if (/head/i.test(name)) {
      const head = new THREE.Mesh(new THREE.SphereGeometry(0.095, 24, 16), skin);
      head.scale.set(0.85, 1.1, 0.95); // upright and facing forward once the first frame says where that is
      head.position.copy(onward).multiplyScalar(0.07);
      joint.add(head);
      state.bodyParts += 1;
      mannequin.head = joint;
      mannequin.headShape = head;
    } else if (/hand|wrist/i.test(name)) {
      capsule(0.032, origin, onward.multiplyScalar(0.09), joint);
    } else if (/foot|ankle/i.test(name)) {
      capsule(0.035, origin, new THREE.Vector3(0, -0.02, 0.1), joint); // a foot with no toe joint: forward (+z)
    } else {
      capsule(0.025, origin, onward.multiplyScalar(0.05), joint);
    }
  });
  mannequin.framed = false; // the first frame sets the camera
}

// A joint's world place as the last poseMannequin left it.
function jointWorld(j) {
  return new THREE.Vector3().setFromMatrixPosition(mannequin.joints[j].matrixWorld);
}

const headWorld = new THREE.Vector3();
function poseMannequin(records) {
  for (let j = 0; j < records.length && j < mannequin.joints.length; j++) {
    const r = records[j], joint = mannequin.joints[j];
    joint.position.set(0.01 * r.Location[0], 0.01 * r.Location[1], 0.01 * r.Location[2]);
    joint.quaternion.set(r.Rotation[0], r.Rotation[1], r.Rotation[2], r.Rotation[3]);
  }
  mannequin.group.updateMatrixWorld(true); // every joint's world place, once a frame
  if (skeleton.head === undefined) return;
  headWorld.copy(jointWorld(skeleton.head));
  if (!mannequin.framed && headWorld.y > 0.3) {
    headHeightM = headWorld.y; // the rest offsets' axes differ between skeletons: the first pose says
    mannequin.framed = true;
    frameCamera();
    dressHead();
  }
  const onScreen = headWorld.clone().project(camera);
  state.headOnScreen = Math.abs(onScreen.x) < 1 && Math.abs(onScreen.y) < 1 && onScreen.z < 1;
}

// A joint's local axes are the skeleton's own (a head's may point its x forward): the
// head's shape and the face are set upright and facing the camera (+z, the authored
// coordinates' front) in the first frame's pose, and turn with the head from there.
function dressHead() {
  const joint = mannequin.head;
  if (!joint) return;
  const inverse = joint.getWorldQuaternion(new THREE.Quaternion()).invert();
  mannequin.headShape.quaternion.copy(inverse);
  const centre = joint.localToWorld(mannequin.headShape.position.clone());
  mannequin.faceAt = joint.worldToLocal(centre.add(new THREE.Vector3(0, -0.005, 0.092)));
  mannequin.faceTurn = inverse;
  showFigure();
}

// The camera: the whole body, or the upper body at a useful size, from the standing
// head height of the session's first frame (skeletons differ: a child's, a giant's).
let headHeightM = 1.6;
function frameCamera() {
  const h = headHeightM;
  const [height, target, distance] = state.view === "upper" ? [0.95 * h, 0.84 * h, 0.95 * h] : [0.66 * h, 0.56 * h, 1.8 * h];
  camera.position.set(0, height, distance);
  camera.lookAt(0, target, 0);
}

function showFigure() {
  const stick = state.figure === "stick" || state.figure === "both";
  const body = state.figure === "mannequin" || state.figure === "both";
  bones.visible = joints.visible = stick;
  mannequin.group.visible = body;
  if (avatar.vrm) avatar.vrm.scene.visible = state.figure === "avatar";
  const onHead = body && mannequin.faceAt !== null;
  if (onHead) {
    face.group.position.copy(mannequin.faceAt); // on the head's front, turning with it
    face.group.quaternion.copy(mannequin.faceTurn);
    mannequin.head.add(face.group);
  } else {
    face.group.quaternion.identity();
    scene.add(face.group); // in front of the stick figure's head, placed each frame
  }
  face.outline.visible = !onHead; // the mannequin's head is the outline
}
for (const [id, key, after] of [["figure", "figure", showFigure], ["view", "view", frameCamera]]) {
  document.getElementById(id).onchange = (event) => {
    state[key] = event.target.value;
    after();
  };
}

function drawFrame(records) {
  // The joints' world positions: the mannequin's forward kinematics (poseMannequin), for
  // the stick figure too.
  const world = records.map((_, j) => jointWorld(j));
  const segments = [];
  for (let j = 1; j < records.length; j++) {
    if (records[j].Parent === 0) continue; // the root is the ground point under the body, not a bone
    const p = world[records[j].Parent], c = world[j];
    segments.push(p.x, p.y, p.z, c.x, c.y, c.z);
  }
  boneGeometry.setAttribute("position", new THREE.Float32BufferAttribute(segments, 3));
  jointGeometry.setAttribute("position", new THREE.Float32BufferAttribute(world.flatMap((v) => [v.x, v.y, v.z]), 3));
  const hand = world[skeleton.hand];
  if (lastHand) state.handPathM += hand.distanceTo(lastHand);
  lastHand = hand;
  return world;
}

function animate() {
  renderer.render(scene, camera);
  requestAnimationFrame(animate);
}
animate();

// ------------------------------------------------------------------ your avatar (VRM, glTF)

// A VRM 0.x / 1.0 file (three-vrm, vendored in vrm.bundle.min.js, MIT) or a glTF humanoid
// whose bones are named as a rig the server knows (GET /humanoid's rigs: Mixamo, the UE5
// mannequin, VRM's names) by file picker or drag and drop, driven by the served motion
// through the server's humanoid map (GET /humanoid's maps: humanoid bone -> served joint). Rest-pose aware: each of the avatar's
// normalized humanoid bones (three-vrm's: identity in its T-pose) is turned so that its
// bone points where the served bone points in world space (the direction to the next
// humanoid bone; for the trunk also its side axis, so it twists as the body does),
// never by copying local rotations, whose rest differs between rigs. The head and hands
// turn as the served ones have turned since the avatar was bound. Face curves drive
// its expressions (its own ARKit-named ones, "perfect sync", else the VRM presets aa, ou,
// ee, blinkLeft, blinkRight).
let humanoidMaps = [];
let humanoidRigs = [];
fetch("/humanoid")
  .then((response) => (response.ok ? response.json() : Promise.reject(new Error(`HTTP ${response.status}`))))
  .then((body) => {
    humanoidMaps = body.maps;
    humanoidRigs = body.rigs;
    bindAvatar(); // an avatar opened before the maps came
  })
  .catch((error) => setStatus(`no humanoid map: ${error.message}`));

// Humanoid bones in parent-first order, each with the bones its direction may aim at
// (the first both rigs have) and, for the trunk, the pair whose difference is its side axis.
const ARMS_SIDE = ["leftUpperArm", "rightUpperArm"];
const AVATAR_BONES = [
  ["hips", ["spine"], ["leftUpperLeg", "rightUpperLeg"]],
  ["spine", ["chest", "upperChest", "neck"], ARMS_SIDE],
  ["chest", ["upperChest", "neck"], ARMS_SIDE],
  ["upperChest", ["neck"], ARMS_SIDE],
  ["neck", ["head"], ARMS_SIDE],
  ["head", [], null],
  ...["left", "right"].flatMap((side) => [
    [`${side}Shoulder`, [`${side}UpperArm`], null],
    [`${side}UpperArm`, [`${side}LowerArm`], null],
    [`${side}LowerArm`, [`${side}Hand`], null],
    [`${side}Hand`, [], null],
    [`${side}UpperLeg`, [`${side}LowerLeg`], null],
    [`${side}LowerLeg`, [`${side}Foot`], null],
    [`${side}Foot`, [`${side}Toes`], null],
    [`${side}Toes`, [], null],
  ]),
];
const avatar = { vrm: null, drive: [], servedIndex: {}, restWorld: {}, restTurn: {}, bindQuats: null, hipsRest: null, servedHipsBind: null, scale: 1, arkit: null };

// A glTF without a VRM extension, as the avatar code drives a VRM: its bones found by
// the names of the known rig that names most of them (three.js's loader drops ":" and
// "." from node names, so Mixamo's "mixamorig:Hips" is its "mixamorigHips"); its raw
// bones driven directly (their rest rotations are whatever the file has: the drive is
// rest-pose aware); no expressions.
function gltfHumanoid(gltf) {
  const found = humanoidRigs.map((rig) => {
    const bones = {};
    for (const [bone, joint] of Object.entries(rig.bones)) {
      const node = gltf.scene.getObjectByName(THREE.PropertyBinding.sanitizeNodeName(joint));
      if (node) bones[vrmName(bone)] = node;
    }
    return { rig, bones };
  });
  const best = found.sort((a, b) => Object.keys(b.bones).length - Object.keys(a.bones).length)[0];
  const required = ["hips", "spine", "head", "leftUpperArm", "leftLowerArm", "leftHand", "rightUpperArm", "rightLowerArm", "rightHand"];
  if (!best || !required.every((bone) => best.bones[bone])) {
    throw new Error(`neither a VRM nor a glTF humanoid with bones named as ${humanoidRigs.map((r) => r.name).join(", ")}`);
  }
  const node = (bone) => best.bones[bone] ?? null;
  return {
    scene: gltf.scene, meta: { name: `glTF (${best.rig.name} names)` }, expressionManager: null,
    humanoid: { getNormalizedBoneNode: node, getRawBoneNode: node }, update() {},
  };
}

function vrmName(unityName) {
  return unityName[0].toLowerCase() + unityName.slice(1); // HumanBodyBones -> VRM humanoid
}

async function loadAvatar(file) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMLoaderPlugin(parser));
  const gltf = await loader.parseAsync(await file.arrayBuffer(), "");
  const vrm = gltf.userData.vrm ?? gltfHumanoid(gltf);
  VRMUtils.rotateVRM0(vrm); // a VRM 0.x faces -z: turned to face +z like 1.0 and the served body
  if (avatar.vrm) scene.remove(avatar.vrm.scene);
  avatar.vrm = vrm;
  scene.add(vrm.scene);
  vrm.scene.updateMatrixWorld(true);
  avatar.restWorld = {};
  avatar.restTurn = {}; // each normalized bone's world rotation at rest: identity, but a VRM 0.x's half turn
  for (const [bone] of AVATAR_BONES) {
    const node = vrm.humanoid.getNormalizedBoneNode(bone);
    if (node) avatar.restWorld[bone] = node.getWorldPosition(new THREE.Vector3());
    if (node) avatar.restTurn[bone] = node.getWorldQuaternion(new THREE.Quaternion());
  }
  avatar.hipsRest = vrm.humanoid.getNormalizedBoneNode("hips").position.clone();
  bindAvatar();
  const figure = document.getElementById("figure");
  figure.querySelector("option[value=avatar]").disabled = false;
  figure.value = state.figure = "avatar";
  showFigure();
  setStatus(`avatar ${file.name}: ${avatar.drive.length} humanoid bones follow the stream`);
}

// Which served joint drives which avatar bone: the first map whose joints the served
// skeleton has. Called when an avatar loads and when a session starts.
function bindAvatar() {
  if (!avatar.vrm || !skeleton) return;
  const map = humanoidMaps.find((m) => Object.values(m.bones).every((joint) => skeleton.names.includes(joint)));
  avatar.servedIndex = {};
  if (map) for (const [bone, joint] of Object.entries(map.bones)) avatar.servedIndex[vrmName(bone)] = skeleton.names.indexOf(joint);
  const has = (bone) => bone !== null && avatar.restWorld[bone] !== undefined && avatar.servedIndex[bone] !== undefined;
  avatar.drive = AVATAR_BONES.filter(([bone]) => has(bone)).map(([bone, aims, side]) => [
    bone,
    aims.find(has) ?? null,
    side && side.every(has) ? side : null,
  ]);
  avatar.bindQuats = null; // the next frame's served rotations are the reference for head and hands
  avatar.arkit = null; // the first frame with curves says which ARKit-named expressions it has
  state.avatar = { name: avatar.vrm.meta?.name ?? "avatar", bones: avatar.drive.length, map: map ? map.name : null, aa: 0 };
}

function servedPosition(bone) {
  return jointWorld(avatar.servedIndex[bone]);
}

function servedQuaternion(bone) {
  return mannequin.joints[avatar.servedIndex[bone]].getWorldQuaternion(new THREE.Quaternion());
}

// The rotation that takes the frame (primary, side) to (primary', side'): primary exactly,
// side as near as it can be.
function frameRotation(primary, side) {
  const y = primary.clone().normalize();
  const x = side.clone().addScaledVector(y, -side.dot(y)).normalize();
  const z = new THREE.Vector3().crossVectors(x, y);
  return new THREE.Quaternion().setFromRotationMatrix(new THREE.Matrix4().makeBasis(x, y, z));
}

function poseAvatar(curves) {
  const vrm = avatar.vrm;
  if (!vrm || !avatar.drive.length) return;
  if (avatar.bindQuats === null) {
    avatar.bindQuats = Object.fromEntries(avatar.drive.map(([bone]) => [bone, servedQuaternion(bone)]));
    avatar.servedHipsBind = servedPosition("hips");
    const restHipsHeight = avatar.restWorld.hips.y, servedHipsHeight = avatar.servedHipsBind.y;
    avatar.scale = servedHipsHeight > 0.1 ? restHipsHeight / servedHipsHeight : 1;
  }
  const parentWorld = new THREE.Quaternion();
  for (const [bone, aim, side] of avatar.drive) {
    const node = vrm.humanoid.getNormalizedBoneNode(bone);
    let world;
    if (aim) {
      const rest = avatar.restWorld[aim].clone().sub(avatar.restWorld[bone]);
      const now = servedPosition(aim).sub(servedPosition(bone));
      if (side) {
        const restSide = avatar.restWorld[side[0]].clone().sub(avatar.restWorld[side[1]]);
        const nowSide = servedPosition(side[0]).sub(servedPosition(side[1]));
        world = frameRotation(now, nowSide).multiply(frameRotation(rest, restSide).invert());
      } else {
        world = new THREE.Quaternion().setFromUnitVectors(rest.normalize(), now.normalize());
      }
    } else {
      world = servedQuaternion(bone).multiply(avatar.bindQuats[bone].clone().invert());
    }
    // ``world`` turns the bone from its rest: its world rotation is that times its rest's
    // (the identity in a VRM 1.0; a VRM 0.x, turned round to face +z, rests half a turn).
    node.parent.getWorldQuaternion(parentWorld).invert();
    node.quaternion.copy(parentWorld.clone().multiply(world.multiply(avatar.restTurn[bone])));
    if (bone === "hips") {
      const moved = servedPosition("hips").sub(avatar.servedHipsBind).multiplyScalar(avatar.scale);
      node.position.copy(avatar.hipsRest).add(moved.applyQuaternion(parentWorld)); // into the parent's axes
    }
    node.updateMatrixWorld(true);
  }
  if (curves && vrm.expressionManager) driveExpressions(vrm.expressionManager, curves);
  vrm.update(1 / 30);
}

// A "perfect sync" avatar has expressions named as the ARKit curves (JawOpen or jawOpen
// ...): they take the curves as they are. The VRM presets are the fallback: the mouth's
// aa/ou/ee when the avatar has no JawOpen of its own, the blinks when no EyeBlink.
function driveExpressions(expressions, curves) {
  if (avatar.arkit === null) {
    const byLowerName = Object.fromEntries(Object.keys(expressions.expressionMap).map((name) => [name.toLowerCase(), name]));
    avatar.arkit = Object.fromEntries(
      Object.keys(curves).filter((curve) => byLowerName[curve.toLowerCase()]).map((curve) => [curve, byLowerName[curve.toLowerCase()]]),
    );
    state.avatar.perfectSync = Object.keys(avatar.arkit).length;
  }
  for (const [curve, expression] of Object.entries(avatar.arkit)) expressions.setValue(expression, curves[curve]);
  const c = (name) => curves[name] ?? 0;
  if (!avatar.arkit.JawOpen) {
    expressions.setValue("aa", Math.min(1, Math.max(0, c("JawOpen") - c("MouthClose"))));
    expressions.setValue("ou", Math.max(c("MouthFunnel"), c("MouthPucker")));
    expressions.setValue("ee", (c("MouthStretchLeft") + c("MouthStretchRight") + c("MouthSmileLeft") + c("MouthSmileRight")) / 4);
  }
  if (!avatar.arkit.EyeBlinkLeft) {
    expressions.setValue("blinkLeft", c("EyeBlinkLeft"));
    expressions.setValue("blinkRight", c("EyeBlinkRight"));
  }
  state.avatar.aa = expressions.getValue("aa");
  state.avatar.jawOpen = avatar.arkit.JawOpen ? expressions.getValue(avatar.arkit.JawOpen) : null;
}

// For tests and the curious: per driven bone with an aim, the angle (degrees) between
// the avatar's raw bone (as the file's rig has it) and the served bone, in world space.
window.avatarDirectionErrors = () => {
  const vrm = avatar.vrm;
  if (!vrm) return null;
  vrm.scene.updateMatrixWorld(true);
  const errors = {};
  for (const [bone, aim] of avatar.drive) {
    if (!aim) continue;
    const from = vrm.humanoid.getRawBoneNode(bone).getWorldPosition(new THREE.Vector3());
    const to = vrm.humanoid.getRawBoneNode(aim).getWorldPosition(new THREE.Vector3());
    const served = servedPosition(aim).sub(servedPosition(bone));
    errors[bone] = THREE.MathUtils.radToDeg(to.sub(from).angleTo(served));
  }
  return errors;
};

function chooseAvatar(file) {
  if (!file) return;
  loadAvatar(file).catch((error) => {
    state.errors.push(`avatar: ${error.message}`);
    setStatus(`${file.name}: ${error.message}`);
  });
}
document.getElementById("avatar").onchange = (event) => chooseAvatar(event.target.files[0]);
stage.addEventListener("dragover", (event) => event.preventDefault());
stage.addEventListener("drop", (event) => {
  event.preventDefault();
  chooseAvatar(event.dataTransfer.files[0]);
});

// ------------------------------------------------------------------ the session

let socket = null;
let audioStop = null; // stops the microphone or the file player
let audioStartMs = null; // when the first audio sample was sent (performance.now())

function setStatus(text) {
  statusBox.textContent = text;
}

function stop() {
  if (audioStop) audioStop();
  audioStop = null;
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify({ type: "end" }));
}

function openSession(start, onReady) {
  stop();
  if (socket) socket.close();
  Object.assign(state, { frames: 0, dropped: 0, latenciesMs: [], arrivals: [], handPathM: 0, ready: null });
  lastHand = null;
  audioStartMs = null;
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/`;
  const ws = new WebSocket(url);
  socket = ws;
  ws.onopen = () => ws.send(JSON.stringify({ type: "start", version: 1, coordinates: "authored", format: "livelink", ...start }));
  ws.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "ready") {
      state.ready = message;
      const names = message.skeleton.names;
      const hand = ["Hand_R", "b_r_wrist", "RightHand"].map((n) => names.indexOf(n)).find((i) => i >= 0);
      const head = ["Head", "b_head", "head"].map((n) => names.indexOf(n)).find((i) => i >= 0);
      skeleton = { names, parents: message.skeleton.parents, hand: hand ?? names.length - 1, head };
      buildMannequin(message.skeleton);
      showFigure();
      bindAvatar();
      face.group.visible = false; // until a frame brings curves
      state.face = null;
      fillClips(message.clips);
      setStatus(`session ${message.session_id}: ${message.source}, ${message.fps} fps`);
      onReady(ws, message);
    } else if (message.type === "frame") {
      state.frames += 1;
      const now = performance.now();
      state.arrivals.push(now);
      if (audioStartMs !== null) state.latenciesMs.push(now - audioStartMs - 1000 * message.time_s);
      poseMannequin(message.joints);
      const world = drawFrame(message.joints);
      poseAvatar(message.curves);
      if (message.curves && skeleton.head !== undefined) drawFace(message.curves, world[skeleton.head]);
    } else if (message.type === "dropped") {
      state.dropped = message.total;
    } else if (message.type === "error") {
      state.errors.push(`${message.code}: ${message.message}`);
      setStatus(`error ${message.code}: ${message.message}`);
    } else if (message.type === "end") {
      setStatus(`ended (${message.reason}): ${message.frames} frames, ${message.dropped} dropped`);
    }
  };
  ws.onclose = () => {
    if (audioStop) audioStop();
    audioStop = null;
  };
}

// The clip list on load, from the server (GET /clips); each session's ready refreshes it.
fetch("/clips")
  .then((response) => (response.ok ? response.json() : Promise.reject(new Error(`HTTP ${response.status}`))))
  .then((body) => fillClips(body.clips))
  .catch((error) => setStatus(`could not list the clips: ${error.message}`));

function fillClips(clips) {
  const select = document.getElementById("clip");
  const chosen = select.value;
  select.replaceChildren(...clips.map((clip) => new Option(clip.name, clip.name, false, clip.name === chosen)));
}

function sendAudio(ws, int16) {
  if (ws.readyState !== WebSocket.OPEN) return;
  if (audioStartMs === null) audioStartMs = performance.now();
  ws.send(int16);
}

function speechStart(rate) {
  return {
    source: "speech",
    sample_rate_hz: rate,
    speaker: Number(document.getElementById("speaker").value),
    gain: Number(document.getElementById("gain").value),
    words_wait_s: 0,
  };
}

function audioContext() {
  try {
    return new AudioContext({ sampleRate: 16000 });
  } catch {
    return new AudioContext(); // its own rate: the server resamples (8-48 kHz)
  }
}

document.getElementById("play-clip").onclick = () => {
  state.session = "clip";
  openSession({ source: "clip" }, (ws) => {
    ws.send(JSON.stringify({ type: "play", clip: document.getElementById("clip").value, loop: true }));
  });
};

document.getElementById("clip").onchange = () => {
  if (state.session === "clip" && socket && socket.readyState === WebSocket.OPEN) {
    socket.send(JSON.stringify({ type: "play", clip: document.getElementById("clip").value, loop: true }));
  }
};

document.getElementById("microphone").onclick = async () => {
  state.session = "microphone";
  const media = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1, echoCancellation: false } });
  const context = audioContext();
  await context.audioWorklet.addModule("/viewer/pcm-worklet.js");
  openSession(speechStart(context.sampleRate), (ws) => {
    const source = context.createMediaStreamSource(media);
    const sender = new AudioWorkletNode(context, "pcm16-sender");
    sender.port.onmessage = (event) => sendAudio(ws, event.data);
    source.connect(sender);
    audioStop = () => {
      source.disconnect();
      media.getTracks().forEach((track) => track.stop());
      context.close();
    };
  });
};

document.getElementById("play-wav").onclick = async () => {
  const file = document.getElementById("wav").files[0];
  if (!file) return setStatus("choose an audio file first");
  state.session = "file";
  const context = audioContext();
  let decoded;
  try {
    decoded = await context.decodeAudioData(await file.arrayBuffer()); // the browser's decoder, at the context's rate
  } catch (error) {
    context.close();
    return setStatus(`${file.name}: the browser cannot decode it (WAV, FLAC, OGG and MP3 play): ${error.message}`);
  }
  const mono = new Float32Array(decoded.length);
  for (let c = 0; c < decoded.numberOfChannels; c++) {
    const channel = decoded.getChannelData(c);
    for (let i = 0; i < mono.length; i++) mono[i] += channel[i] / decoded.numberOfChannels;
  }
  const rate = decoded.sampleRate, step = Math.round(rate / 50); // 20 ms chunks at real time
  openSession(speechStart(rate), (ws) => {
    let sent = 0, timer = null;
    const origin = performance.now();
    const tick = () => {
      while (sent < mono.length && (sent / rate) * 1000 <= performance.now() - origin) {
        const chunk = mono.subarray(sent, sent + step);
        const int16 = new Int16Array(chunk.length);
        for (let i = 0; i < chunk.length; i++) int16[i] = Math.max(-1, Math.min(1, chunk[i])) * 0x7fff;
        sendAudio(ws, int16.buffer);
        sent += chunk.length;
      }
      if (sent >= mono.length) {
        audioStop = null;
        ws.send(JSON.stringify({ type: "end" }));
        return;
      }
      timer = setTimeout(tick, 10);
    };
    tick();
    audioStop = () => clearTimeout(timer);
    context.close();
  });
};

for (const id of ["speaker", "gain"]) {
  document.getElementById(id).onchange = () => {
    if (state.session !== "clip" && socket && socket.readyState === WebSocket.OPEN && state.ready) {
      const value = Number(document.getElementById(id).value);
      socket.send(JSON.stringify({ type: "style", [id]: value }));
    }
  };
}

document.getElementById("stop").onclick = stop;

// ------------------------------------------------------------------ the numbers

function median(values) {
  if (!values.length) return null;
  const sorted = [...values].sort((a, b) => a - b);
  return sorted[Math.floor(sorted.length / 2)];
}

setInterval(() => {
  if (!state.ready) return;
  const now = performance.now();
  state.arrivals = state.arrivals.filter((t) => now - t < 1000);
  state.latenciesMs = state.latenciesMs.slice(-300);
  const latency = median(state.latenciesMs);
  statsBox.textContent = [
    `frames    ${state.frames}`,
    `fps       ${state.arrivals.length}`,
    `latency   ${latency === null ? "n/a (clips)" : `${latency.toFixed(0)} ms, audio -> frame`}`,
    `dropped   ${state.dropped}`,
    `errors    ${state.errors.length}`,
  ].join("\n");
}, 250);
