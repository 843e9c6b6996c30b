// posecast wire protocol codec for browsers and node (ES module, no dependencies, no build).
//
// Decodes what a posecast server sends, exactly as protocol/SPEC.md says: binary pose
// frames (encodings f32, q16, pca), and control messages as JSON text or msgpack binary.
// Quaternions come out x, y, z, w (three.js's Quaternion order); lengths in metres; axes
// right-handed, +Y up, characters face +Z. Every decoder throws ProtocolError only.
// Tested against protocol/vectors by clients/web/test/codec.test.mjs.

export const PROTOCOL_VERSION = "1.0";
export const HEADER_SIZE = 40;
export const FRAME_VERSION = 1;
export const FLAG_INDEX_U32 = 0x01;
export const FLAG_WORLD_POSITIONS = 0x02;
export const FLAG_FACE = 0x04;
export const FLAG_NO_BODY = 0x08;
/** Eye angle step of the face channel, radians (SPEC.md 4.5). */
export const EYE_STEP = Math.PI / 360;
/** The 52 ARKit blendshapes in wire order (bit i of a face mask is shape i). */
export const ARKIT_NAMES = [
  "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
  "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
  "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
  "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft",
  "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
  "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
  "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
  "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
  "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
  "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
  "noseSneerRight", "tongueOut",
];
/** Encoding code (header byte 6) -> name. */
export const ENCODINGS = Object.freeze({ 0: "f32", 1: "q16", 2: "pca" });

const Q16_SCALE = 16383 * Math.SQRT2;
const LITTLE_ENDIAN_HOST = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/** The only error the decoders throw; `code` is one of SPEC.md's error codes. */
export class ProtocolError extends Error {
  /** @param {string} code @param {string} message */
  constructor(code, message) {
    super(`${code}: ${message}`);
    this.name = "ProtocolError";
    this.code = code;
  }
}

/**
 * @param {ArrayBuffer | ArrayBufferView} data
 * @returns {Uint8Array}
 */
function bytesOf(data) {
  // a plain Uint8Array view even for node's Buffer, whose slice() does not copy
  if (data instanceof Uint8Array && data.constructor === Uint8Array) return data;
  if (ArrayBuffer.isView(data)) return new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  if (data instanceof ArrayBuffer) return new Uint8Array(data);
  throw new ProtocolError("malformed_frame", "expected an ArrayBuffer or a typed array");
}

/**
 * What a binary WebSocket message holds, from its first byte (SPEC.md, "Binary messages").
 * @param {ArrayBuffer | ArrayBufferView} data
 * @returns {"pose_frame" | "msgpack" | "unknown"}
 */
export function binaryKind(data) {
  const b = bytesOf(data);
  if (b.length === 0) return "unknown";
  if (b[0] === 0x50) return "pose_frame";
  if ((b[0] >= 0x80 && b[0] <= 0x8f) || b[0] === 0xde || b[0] === 0xdf) return "msgpack";
  return "unknown";
}

/**
 * Decode any server message: a text message is JSON, a binary one a pose frame or msgpack.
 * @param {string | ArrayBuffer | ArrayBufferView} data
 * @param {{basis?: PcaBasis | null}} [options] the PCA basis for pca frames
 * @returns {{kind: "control", message: Record<string, any>} | {kind: "pose_frame", frame: PoseFrame} | {kind: "unknown"}}
 */
export function decodeMessage(data, options = {}) {
  if (typeof data === "string") return { kind: "control", message: parseControlMessage(data) };
  const kind = binaryKind(data);
  if (kind === "pose_frame") return { kind, frame: decodeFrame(data, options) };
  if (kind === "msgpack") return { kind: "control", message: parseControlMessage(data) };
  return { kind: "unknown" }; // clients ignore what they do not know
}

/**
 * Parse a control message (JSON text or msgpack map) into an object with a string `type`.
 * Unknown types and fields are returned as they are, for the caller to ignore.
 * @param {string | ArrayBuffer | ArrayBufferView} data
 * @returns {Record<string, any>}
 */
export function parseControlMessage(data) {
  let obj;
  if (typeof data === "string") {
    try {
      obj = JSON.parse(data);
    } catch (e) {
      throw new ProtocolError("malformed_json", `invalid JSON: ${/** @type {Error} */ (e).message}`);
    }
  } else {
    const b = bytesOf(data);
    if (binaryKind(b) !== "msgpack") {
      throw new ProtocolError("malformed_msgpack", "a binary control message must be a msgpack map");
    }
    obj = decodeMsgpack(b);
  }
  if (obj === null || typeof obj !== "object" || Array.isArray(obj)) {
    throw new ProtocolError("not_an_object", "a control message must be an object");
  }
  if (typeof obj.type !== "string") {
    throw new ProtocolError("missing_field", "message.type must be a string");
  }
  return obj;
}

/**
 * Encode a client control message as JSON text (the server also accepts msgpack).
 * @param {Record<string, any>} message e.g. {type: "subscribe", encoding: "q16"}
 * @returns {string}
 */
export function encodeClientMessage(message) {
  if (typeof message.type !== "string") throw new TypeError("a message needs a string type");
  return JSON.stringify(message);
}

const textDecoder = new TextDecoder("utf-8", { fatal: true });

/**
 * Minimal msgpack decoder: nil, bool, ints, float32/64, str, bin, array, map (string keys).
 * @param {ArrayBuffer | ArrayBufferView} data
 * @returns {any}
 */
export function decodeMsgpack(data) {
  const b = bytesOf(data);
  const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
  let pos = 0;
  const fail = (/** @type {string} */ why) => {
    throw new ProtocolError("malformed_msgpack", `invalid msgpack at byte ${pos}: ${why}`);
  };
  const need = (/** @type {number} */ n) => {
    if (pos + n > b.length) fail("truncated");
  };
  const str = (/** @type {number} */ n) => {
    need(n);
    let s;
    try {
      s = textDecoder.decode(b.subarray(pos, pos + n));
    } catch {
      fail("invalid UTF-8");
    }
    pos += n;
    return s;
  };
  /** @returns {any} */
  const value = (depth = 0) => {
    if (depth > 64) fail("nested too deeply");
    need(1);
    const t = b[pos++];
    if (t <= 0x7f) return t;
    if (t >= 0xe0) return t - 0x100;
    if (t >= 0x80 && t <= 0x8f) return map(t & 0x0f, depth);
    if (t >= 0x90 && t <= 0x9f) return array(t & 0x0f, depth);
    if (t >= 0xa0 && t <= 0xbf) return str(t & 0x1f);
    const rd = (/** @type {number} */ n, /** @type {(o: number) => any} */ f) => {
      need(n);
      const v = f(pos);
      pos += n;
      return v;
    };
    switch (t) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: case 0xc5: case 0xc6: {
        const n = t === 0xc4 ? rd(1, (o) => dv.getUint8(o)) : t === 0xc5 ? rd(2, (o) => dv.getUint16(o)) : rd(4, (o) => dv.getUint32(o));
        need(n);
        const out = b.slice(pos, pos + n);
        pos += n;
        return out;
      }
      case 0xca: return rd(4, (o) => dv.getFloat32(o));
      case 0xcb: return rd(8, (o) => dv.getFloat64(o));
      case 0xcc: return rd(1, (o) => dv.getUint8(o));
      case 0xcd: return rd(2, (o) => dv.getUint16(o));
      case 0xce: return rd(4, (o) => dv.getUint32(o));
      case 0xcf: return safe(rd(8, (o) => dv.getBigUint64(o)));
      case 0xd0: return rd(1, (o) => dv.getInt8(o));
      case 0xd1: return rd(2, (o) => dv.getInt16(o));
      case 0xd2: return rd(4, (o) => dv.getInt32(o));
      case 0xd3: return safe(rd(8, (o) => dv.getBigInt64(o)));
      case 0xd9: return str(rd(1, (o) => dv.getUint8(o)));
      case 0xda: return str(rd(2, (o) => dv.getUint16(o)));
      case 0xdb: return str(rd(4, (o) => dv.getUint32(o)));
      case 0xdc: return array(rd(2, (o) => dv.getUint16(o)), depth);
      case 0xdd: return array(rd(4, (o) => dv.getUint32(o)), depth);
      case 0xde: return map(rd(2, (o) => dv.getUint16(o)), depth);
      case 0xdf: return map(rd(4, (o) => dv.getUint32(o)), depth);
      default: return fail(`unsupported type byte 0x${t.toString(16)}`);
    }
  };
  const array = (/** @type {number} */ n, /** @type {number} */ depth) => {
    if (n > b.length - pos) fail("array longer than the message");
    const out = new Array(n);
    for (let i = 0; i < n; i++) out[i] = value(depth + 1);
    return out;
  };
  const map = (/** @type {number} */ n, /** @type {number} */ depth) => {
    if (n > b.length - pos) fail("map longer than the message");
    /** @type {Record<string, any>} */
    const out = {};
    for (let i = 0; i < n; i++) {
      const k = value(depth + 1);
      if (typeof k !== "string") fail("map keys must be strings");
      out[k] = value(depth + 1);
    }
    return out;
  };
  const v = value();
  if (pos !== b.length) fail("extra bytes after the message");
  return v;
}

/** @param {bigint} v */
function safe(v) {
  return v >= BigInt(Number.MIN_SAFE_INTEGER) && v <= BigInt(Number.MAX_SAFE_INTEGER) ? Number(v) : v;
}

/**
 * @typedef {object} FrameHeader
 * @property {number} headerSize
 * @property {"f32" | "q16" | "pca"} encoding
 * @property {number} flags
 * @property {number | bigint} frameNumber a BigInt only beyond 2**53
 * @property {number} timestamp server time of the tick, Unix seconds
 * @property {number} tableVersion
 * @property {number} count N characters
 * @property {number} joints J joints
 * @property {number} k PCA coefficients (0 unless pca)
 * @property {number} basisId
 * @property {number} subscription
 */

/**
 * @typedef {object} PoseFrame
 * @property {number | bigint} frameNumber
 * @property {number} timestamp
 * @property {number} tableVersion
 * @property {number} subscription
 * @property {"f32" | "q16" | "pca"} encoding
 * @property {number} count
 * @property {number} joints
 * @property {Uint32Array} charIndices (N) indices into the character table
 * @property {Uint8Array} valid (N) 1 where the character's pose is valid
 * @property {Float32Array} rootPositions (N * 3) metres
 * @property {Float32Array} rotations (N * J * 4) local rotations x, y, z, w
 * @property {Float32Array | null} worldPositions (N * J * 3) metres, when subscribed
 * @property {number} basisId
 * @property {Float32Array | null} pcaCoefficients (N * k), pca only
 * @property {Float32Array | null} rootHeading (N) radians about +Y, pca only
 * @property {boolean} body false for a frame of the face alone (rootPositions zeros, no rotations)
 * @property {Float32Array | null} faceWeights (N * 52) ARKit weights in ARKIT_NAMES order, with the face
 * @property {Float32Array | null} eyes (N * 4) left yaw, left pitch, right yaw, right pitch, radians
 */

/**
 * @typedef {object} PcaBasis
 * @property {number} id
 * @property {number} joints
 * @property {number} numComponents
 * @property {Float64Array} mean (3J)
 * @property {Float64Array} components (K * 3J), row-major
 */

// arithmetic, not bit operations: offsets of hostile headers exceed 32 bits
const pad4 = (/** @type {number} */ n) => Math.ceil(n / 4) * 4;

/**
 * Byte ranges of a frame's sections (SPEC.md, "Sections").
 * @param {number} n @param {number} j @param {string} encoding @param {number} k @param {number} flags
 * @returns {Record<string, [number, number]>} name -> [offset, size]; "total" -> [0, length]
 */
export function frameLayout(n, j, encoding, k, flags, faceShapes = 0) {
  /** @type {Record<string, [number, number]>} */
  const out = {};
  let off = HEADER_SIZE;
  const add = (/** @type {string} */ name, /** @type {number} */ size) => {
    out[name] = [off, size];
    off = pad4(off + size);
  };
  add("indices", n * (flags & FLAG_INDEX_U32 ? 4 : 2));
  add("valid", Math.ceil(n / 8));
  if (!(flags & FLAG_NO_BODY)) {
    add("root", n * 12);
    if (encoding === "f32") add("rotations", n * j * 16);
    else if (encoding === "q16") add("rotations", n * j * 6);
    else {
      add("scales", 4 * k);
      add("heading", 2 * n);
      add("coefficients", 2 * n * k);
    }
    if (flags & FLAG_WORLD_POSITIONS) add("world", n * j * 12);
  }
  if (flags & FLAG_FACE) {
    add("face_mask", 8);
    add("eyes", 4 * n);
    add("face", n * faceShapes);
  }
  out.total = [0, off];
  return out;
}

const popcount = (/** @type {number} */ v) => {
  let c = 0;
  for (let x = v >>> 0; x; x >>>= 1) c += x & 1;
  return c;
};

/**
 * Read and check a pose frame's 40-byte header.
 * @param {ArrayBuffer | ArrayBufferView} data
 * @returns {FrameHeader}
 */
export function readFrameHeader(data) {
  const b = bytesOf(data);
  if (b.length < HEADER_SIZE) {
    throw new ProtocolError("malformed_frame", `a pose frame has at least ${HEADER_SIZE} bytes, got ${b.length}`);
  }
  const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
  if (b[0] !== 0x50 || b[1] !== 0x43 || b[2] !== 1) {
    throw new ProtocolError("malformed_frame", "not a pose frame: bytes 0..2 must be 50 43 01");
  }
  if (b[3] !== FRAME_VERSION) {
    throw new ProtocolError("unsupported_version", `pose frame major version ${b[3]}, this decoder reads ${FRAME_VERSION}`);
  }
  const headerSize = dv.getUint16(4, true);
  if (headerSize < HEADER_SIZE || headerSize % 4) {
    throw new ProtocolError("malformed_frame", `header size must be a multiple of 4 >= 40, got ${headerSize}`);
  }
  const encoding = /** @type {"f32" | "q16" | "pca" | undefined} */ (ENCODINGS[/** @type {0|1|2} */ (b[6])]);
  if (encoding === undefined) throw new ProtocolError("malformed_frame", `unknown encoding code ${b[6]}`);
  const k = dv.getUint16(34, true);
  if ((encoding === "pca") !== k > 0) {
    throw new ProtocolError("malformed_frame", `k must be > 0 exactly for pca frames, got k=${k}`);
  }
  const timestamp = dv.getFloat64(16, true);
  if (!Number.isFinite(timestamp)) throw new ProtocolError("malformed_frame", "timestamp is not finite");
  return {
    headerSize,
    encoding,
    flags: b[7],
    frameNumber: safe(dv.getBigUint64(8, true)),
    timestamp,
    tableVersion: dv.getUint32(24, true),
    count: dv.getUint32(28, true),
    joints: dv.getUint16(32, true),
    k,
    basisId: dv.getUint16(36, true),
    subscription: dv.getUint16(38, true),
  };
}

/**
 * Copy `count` little-endian elements of `Type` starting at byte `off` of `b`.
 * @template {Float32Array | Uint16Array | Int16Array | Uint32Array} T
 * @param {Uint8Array} b @param {number} off @param {number} count
 * @param {{new(buf: ArrayBuffer): T, BYTES_PER_ELEMENT: number}} Type
 * @param {string} getter DataView getter for hosts that are not little-endian
 * @returns {T}
 */
function readArray(b, off, count, Type, getter) {
  b = bytesOf(b);
  const size = count * Type.BYTES_PER_ELEMENT;
  const copy = b.slice(off, off + size).buffer; // aligned at 0
  if (LITTLE_ENDIAN_HOST) return new Type(copy);
  const dv = new DataView(copy);
  const out = new Type(new ArrayBuffer(size));
  // @ts-ignore dynamic getter name
  for (let i = 0; i < count; i++) out[i] = dv[getter](i * Type.BYTES_PER_ELEMENT, true);
  return out;
}

/**
 * Decode a pose frame (SPEC.md, "Pose frames"). Trailing bytes and unknown flag bits are
 * ignored (a later minor version's additions).
 * @param {ArrayBuffer | ArrayBufferView} data
 * @param {{basis?: PcaBasis | null}} [options] the PCA basis announced by pca_basis (pca only)
 * @returns {PoseFrame}
 */
export function decodeFrame(data, options = {}) {
  const b = bytesOf(data);
  const h = readFrameHeader(b);
  const { count: n, joints: j, k } = h;
  const shift = h.headerSize - HEADER_SIZE;
  let faceShapes = 0;
  let maskLo = 0;
  let maskHi = 0;
  if (h.flags & FLAG_FACE) { // the shape count is in the mask: read it first
    const off = frameLayout(n, j, h.encoding, k, h.flags).face_mask[0] + shift;
    if (b.length < off + 8) {
      throw new ProtocolError("malformed_frame", `a frame with a face needs at least ${off + 8} bytes, got ${b.length}`);
    }
    const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
    maskLo = dv.getUint32(off, true);
    maskHi = dv.getUint32(off + 4, true);
    faceShapes = popcount(maskLo) + popcount(maskHi);
  }
  const layout = frameLayout(n, j, h.encoding, k, h.flags, faceShapes);
  const total = layout.total[1] + shift;
  if (b.length < total) {
    throw new ProtocolError("malformed_frame", `a ${h.encoding} frame of ${n} characters and ${j} joints needs ${total} bytes, got ${b.length}`);
  }
  const at = (/** @type {string} */ name) => layout[name][0] + shift;
  const charIndices = h.flags & FLAG_INDEX_U32
    ? readArray(b, at("indices"), n, Uint32Array, "getUint32")
    : Uint32Array.from(readArray(b, at("indices"), n, Uint16Array, "getUint16"));
  const valid = new Uint8Array(n);
  for (let i = 0; i < n; i++) valid[i] = (b[at("valid") + (i >> 3)] >> (i & 7)) & 1;
  const body = !(h.flags & FLAG_NO_BODY);
  const rootPositions = body ? readArray(b, at("root"), n * 3, Float32Array, "getFloat32") : new Float32Array(n * 3);
  let rotations;
  let pcaCoefficients = null;
  let rootHeading = null;
  if (!body) {
    rotations = new Float32Array(0);
  } else if (h.encoding === "f32") {
    rotations = readArray(b, at("rotations"), n * j * 4, Float32Array, "getFloat32");
  } else if (h.encoding === "q16") {
    rotations = unpackSmallestThree(readArray(b, at("rotations"), n * j * 3, Uint16Array, "getUint16"));
  } else {
    const basis = options.basis;
    if (!basis || basis.id !== h.basisId) {
      throw new ProtocolError("pca_basis_missing", `this pca frame needs PCA basis ${h.basisId}`);
    }
    if (basis.joints !== j || basis.numComponents < k) {
      throw new ProtocolError("malformed_frame", `frame has ${j} joints and k=${k}; basis ${basis.id} has ${basis.joints} joints and ${basis.numComponents} components`);
    }
    const scales = readArray(b, at("scales"), k, Float32Array, "getFloat32");
    const hq = readArray(b, at("heading"), n, Int16Array, "getInt16");
    const cq = readArray(b, at("coefficients"), n * k, Int16Array, "getInt16");
    rootHeading = new Float32Array(n);
    pcaCoefficients = new Float32Array(n * k);
    for (let i = 0; i < n; i++) rootHeading[i] = (hq[i] * Math.PI) / 32768;
    for (let i = 0; i < n * k; i++) pcaCoefficients[i] = (cq[i] * scales[i % k]) / 32767;
    rotations = reconstructPca(basis, pcaCoefficients, rootHeading, n, k);
  }
  const worldPositions = body && h.flags & FLAG_WORLD_POSITIONS
    ? readArray(b, at("world"), n * j * 3, Float32Array, "getFloat32")
    : null;
  let faceWeights = null;
  let eyes = null;
  if (h.flags & FLAG_FACE) {
    /** @type {number[]} */
    const cols = [];
    for (let i = 0; i < 32; i++) if ((maskLo >>> i) & 1) cols.push(i);
    for (let i = 0; i < 32; i++) if ((maskHi >>> i) & 1) cols.push(32 + i);
    faceWeights = new Float32Array(n * ARKIT_NAMES.length);
    const fo = at("face");
    for (let c = 0; c < n; c++) {
      for (let m = 0; m < cols.length; m++) {
        // shapes of a later minor version (bits >= 52) are skipped
        if (cols[m] < ARKIT_NAMES.length) faceWeights[c * ARKIT_NAMES.length + cols[m]] = b[fo + c * cols.length + m] / 255;
      }
    }
    eyes = new Float32Array(n * 4);
    const eo = at("eyes");
    for (let i = 0; i < n * 4; i++) eyes[i] = ((b[eo + i] << 24) >> 24) * EYE_STEP; // int8
  }
  return {
    frameNumber: h.frameNumber,
    timestamp: h.timestamp,
    tableVersion: h.tableVersion,
    subscription: h.subscription,
    encoding: h.encoding,
    count: n,
    joints: j,
    charIndices,
    valid,
    rootPositions,
    rotations,
    worldPositions,
    basisId: h.basisId,
    pcaCoefficients,
    rootHeading,
    body,
    faceWeights,
    eyes,
  };
}

/**
 * Smallest-three words (M * 3 uint16) -> quaternions (M * 4) x, y, z, w (SPEC.md, "q16").
 * @param {Uint16Array} words
 * @returns {Float32Array}
 */
export function unpackSmallestThree(words) {
  const m = words.length / 3;
  const out = new Float32Array(m * 4);
  for (let i = 0; i < m; i++) {
    const w0 = words[3 * i], w1 = words[3 * i + 1], w2 = words[3 * i + 2];
    const drop = (w0 & 1) | ((w1 & 1) << 1);
    const a = ((w0 >> 1) - 16384) / Q16_SCALE;
    const c = ((w1 >> 1) - 16384) / Q16_SCALE;
    const d = ((w2 >> 1) - 16384) / Q16_SCALE;
    const big = Math.sqrt(Math.max(0, 1 - a * a - c * c - d * d));
    const o = 4 * i;
    // the three kept components fill the places other than `drop`, in x, y, z, w order
    out[o] = drop === 0 ? big : a;
    out[o + 1] = drop === 0 ? a : drop === 1 ? big : c;
    out[o + 2] = drop <= 1 ? c : drop === 2 ? big : d;
    out[o + 3] = drop === 3 ? big : d;
  }
  return out;
}

/**
 * Read a pca_basis message.
 * @param {Record<string, any>} msg
 * @returns {PcaBasis}
 */
export function pcaBasisFromMessage(msg) {
  const int = (/** @type {string} */ f, /** @type {number} */ lo, /** @type {number} */ hi) => {
    const v = msg[f];
    if (!Number.isInteger(v) || v < lo || v > hi) throw new ProtocolError("invalid_field", `pca_basis.${f} must be an integer in ${lo}..${hi}`);
    return v;
  };
  const id = int("id", 0, 0xffff);
  const joints = int("joints", 1, 0xffff);
  const numComponents = int("num_components", 1, 3 * joints);
  const f32 = (/** @type {string} */ f, /** @type {number} */ count) => {
    if (typeof msg[f] !== "string") throw new ProtocolError("invalid_field", `pca_basis.${f} must be a base64 string`);
    let bin;
    try {
      bin = atob(msg[f]);
    } catch {
      throw new ProtocolError("invalid_field", `pca_basis.${f} is not base64`);
    }
    if (bin.length !== 4 * count) throw new ProtocolError("invalid_field", `pca_basis.${f} must hold ${count} float32`);
    const bytes = Uint8Array.from(bin, (ch) => ch.charCodeAt(0));
    return Float64Array.from(readArray(bytes, 0, count, Float32Array, "getFloat32"));
  };
  return {
    id,
    joints,
    numComponents,
    mean: f32("mean", 3 * joints),
    components: f32("components", numComponents * 3 * joints),
  };
}

/**
 * Poses from PCA coefficients: features = mean + c * components (exp maps of every joint,
 * the root's heading removed), then root = yaw(heading) * root. Returns (N * J * 4) x, y, z, w.
 * @param {PcaBasis} basis @param {Float32Array} coeffs (N * k) @param {Float32Array} heading (N)
 * @param {number} n @param {number} k
 * @returns {Float32Array}
 */
export function reconstructPca(basis, coeffs, heading, n, k) {
  const d = 3 * basis.joints;
  const out = new Float32Array(n * basis.joints * 4);
  const x = new Float64Array(d);
  for (let i = 0; i < n; i++) {
    x.set(basis.mean);
    for (let c = 0; c < k; c++) {
      const v = coeffs[i * k + c];
      const row = c * d;
      for (let e = 0; e < d; e++) x[e] += v * basis.components[row + e];
    }
    for (let jt = 0; jt < basis.joints; jt++) {
      const rx = x[3 * jt], ry = x[3 * jt + 1], rz = x[3 * jt + 2];
      const theta = Math.hypot(rx, ry, rz);
      const s = theta < 1e-4 ? 0.5 - (theta * theta) / 48 : Math.sin(theta / 2) / theta;
      let qx = rx * s, qy = ry * s, qz = rz * s, qw = Math.cos(theta / 2);
      if (jt === 0) {
        // yaw(h) * q with yaw(h) = (0, sin(h/2), 0, cos(h/2))
        const sy = Math.sin(heading[i] / 2), cy = Math.cos(heading[i] / 2);
        [qx, qy, qz, qw] = [cy * qx + sy * qz, cy * qy + sy * qw, cy * qz - sy * qx, cy * qw - sy * qy];
      }
      const o = (i * basis.joints + jt) * 4;
      out[o] = qx; out[o + 1] = qy; out[o + 2] = qz; out[o + 3] = qw;
    }
  }
  return out;
}

/**
 * World joint positions from local rotations (the schema message's skeleton).
 * @param {{parents: number[], offsets: number[][]}} schema the schema message
 * @param {ArrayLike<number>} rootPositions (N * 3) metres
 * @param {ArrayLike<number>} rotations (N * J * 4) x, y, z, w
 * @param {number} n characters
 * @returns {Float64Array} (N * J * 3) metres
 */
export function forwardKinematics(schema, rootPositions, rotations, n) {
  const j = schema.parents.length;
  const pos = new Float64Array(n * j * 3);
  const wq = new Float64Array(j * 4);
  for (let i = 0; i < n; i++) {
    for (let jt = 0; jt < j; jt++) {
      const o = (i * j + jt) * 4;
      const lx = rotations[o], ly = rotations[o + 1], lz = rotations[o + 2], lw = rotations[o + 3];
      const p = schema.parents[jt];
      const po = (i * j + jt) * 3;
      if (p < 0) {
        wq.set([lx, ly, lz, lw], 0);
        pos[po] = rootPositions[3 * i]; pos[po + 1] = rootPositions[3 * i + 1]; pos[po + 2] = rootPositions[3 * i + 2];
        continue;
      }
      const ax = wq[4 * p], ay = wq[4 * p + 1], az = wq[4 * p + 2], aw = wq[4 * p + 3];
      // rotate the rest offset by the parent's world rotation: v + w t + u x t, t = 2 u x v
      const [vx, vy, vz] = schema.offsets[jt];
      const tx = 2 * (ay * vz - az * vy), ty = 2 * (az * vx - ax * vz), tz = 2 * (ax * vy - ay * vx);
      const pp = (i * j + p) * 3;
      pos[po] = pos[pp] + vx + aw * tx + (ay * tz - az * ty);
      pos[po + 1] = pos[pp + 1] + vy + aw * ty + (az * tx - ax * tz);
      pos[po + 2] = pos[pp + 2] + vz + aw * tz + (ax * ty - ay * tx);
      wq[4 * jt] = aw * lx + ax * lw + ay * lz - az * ly;
      wq[4 * jt + 1] = aw * ly - ax * lz + ay * lw + az * lx;
      wq[4 * jt + 2] = aw * lz + ax * ly - ay * lx + az * lw;
      wq[4 * jt + 3] = aw * lw - ax * lx - ay * ly - az * lz;
    }
  }
  return pos;
}
