// Every golden vector of protocol/vectors decodes to its *.decoded.json (node --test).
import { test } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import { dirname, join } from "node:path";

import {
  ProtocolError,
  binaryKind,
  decodeFrame,
  decodeMessage,
  decodeMsgpack,
  forwardKinematics,
  parseControlMessage,
  pcaBasisFromMessage,
  readFrameHeader,
} from "../src/codec.js";

const VECTORS = join(dirname(fileURLToPath(import.meta.url)), "..", "..", "..", "protocol", "vectors");
const read = (name) => readFileSync(join(VECTORS, name));
const readJson = (name) => JSON.parse(read(name).toString("utf-8"));
const manifest = readJson("MANIFEST.json");
const basis = pcaBasisFromMessage(readJson("server_pca_basis.json"));

function assertClose(actual, expected, tol, what) {
  const flat = expected.flat(Infinity);
  assert.equal(actual.length, flat.length, `${what}: length`);
  for (let i = 0; i < flat.length; i++) {
    if (Math.abs(actual[i] - flat[i]) > tol) {
      assert.fail(`${what}[${i}] = ${actual[i]}, want ${flat[i]} (tolerance ${tol})`);
    }
  }
}

test("the manifest lists frames of every encoding and both control forms", () => {
  const kinds = new Set(manifest.map((e) => e.kind));
  assert.deepEqual([...kinds].sort(), ["control_json", "control_msgpack", "pose_frame"]);
  const encodings = new Set(
    manifest.filter((e) => e.kind === "pose_frame").map((e) => readJson(e.decoded).encoding),
  );
  assert.deepEqual([...encodings].sort(), ["f32", "pca", "q16"]);
});

for (const entry of manifest) {
  test(`vector ${entry.name} decodes to its decoded.json`, () => {
    const raw = read(entry.file);
    const want = readJson(entry.decoded);
    if (entry.kind === "control_json") {
      assert.deepEqual(parseControlMessage(raw.toString("utf-8")), want);
      assert.deepEqual(decodeMessage(raw.toString("utf-8")).message, want);
      return;
    }
    if (entry.kind === "control_msgpack") {
      assert.equal(binaryKind(raw), "msgpack");
      assert.deepEqual(parseControlMessage(raw), want);
      return;
    }
    assert.equal(binaryKind(raw), "pose_frame");
    const got = decodeMessage(raw, { basis }).frame;
    assert.equal(got.frameNumber, want.frame_number);
    assert.equal(got.timestamp, want.timestamp);
    assert.equal(got.tableVersion, want.table_version);
    assert.equal(got.subscription, want.subscription);
    assert.equal(got.encoding, want.encoding);
    assert.equal(got.joints, want.joints);
    assert.deepEqual([...got.charIndices], want.char_indices);
    assert.deepEqual([...got.valid].map(Boolean), want.valid);
    assert.equal(got.body, want.body !== false);
    if (want.body !== false) {
      assertClose(got.rootPositions, want.root_positions, 0, "root_positions");
      // f32 is exact; q16 and pca are computed in float64 here, float32 in Python
      const tol = want.encoding === "f32" ? 0 : 2e-6;
      assertClose(got.rotations, want.rotations_xyzw, tol, "rotations_xyzw");
    }
    if (want.face_weights) {
      assertClose(got.faceWeights, want.face_weights, 1e-7, "face_weights");
      assertClose(got.eyes, want.eyes, 1e-7, "eyes");
    } else {
      assert.equal(got.faceWeights, null);
    }
    if (want.world_positions) assertClose(got.worldPositions, want.world_positions, 0, "world");
    else assert.equal(got.worldPositions, null);
    if (want.encoding === "pca") {
      assert.equal(got.basisId, want.basis_id);
      assert.equal(got.pcaCoefficients.length, got.count * want.k);
      assertClose(got.pcaCoefficients, want.pca_coefficients, 1e-6, "pca_coefficients");
      assertClose(got.rootHeading, want.root_heading, 1e-6, "root_heading");
    }
  });
}

test("forward kinematics of a q16 frame matches the server's world positions within 1 mm", () => {
  const schema = readJson("server_schema.json");
  const frame = decodeFrame(read("frame_q16_world.bin"));
  const fk = forwardKinematics(schema, frame.rootPositions, frame.rotations, frame.count);
  let worst = 0;
  for (let i = 0; i < fk.length; i++) worst = Math.max(worst, Math.abs(fk[i] - frame.worldPositions[i]));
  assert.ok(worst < 1e-3, `worst joint error ${worst} m`);
});

test("malformed frames throw ProtocolError with the spec's codes", () => {
  const raw = new Uint8Array(read("frame_q16.bin"));
  const expectCode = (bytes, code, options) =>
    assert.throws(() => decodeFrame(bytes, options), (e) => e instanceof ProtocolError && e.code === code);
  expectCode(raw.slice(0, 39), "malformed_frame");
  expectCode(raw.slice(0, raw.length - 1), "malformed_frame");
  const v2 = raw.slice();
  v2[3] = 2;
  expectCode(v2, "unsupported_version");
  const enc = raw.slice();
  enc[6] = 9;
  expectCode(enc, "malformed_frame");
  expectCode(new Uint8Array(read("frame_pca.bin")), "pca_basis_missing", {});
  assert.equal(readFrameHeader(raw).count, 3);
  // forward compatibility: trailing bytes are ignored
  const longer = new Uint8Array(raw.length + 8);
  longer.set(raw);
  assert.deepEqual([...decodeFrame(longer).rotations], [...decodeFrame(raw).rotations]);
});

test("random bytes never throw anything but ProtocolError", () => {
  let seed = 12345;
  const rand = () => ((seed = (seed * 1103515245 + 12345) % 2 ** 31) / 2 ** 31);
  const frames = manifest.filter((e) => e.kind === "pose_frame").map((e) => new Uint8Array(read(e.file)));
  for (let t = 0; t < 2000; t++) {
    const base = frames[t % frames.length].slice();
    base[Math.floor(rand() * base.length)] = Math.floor(rand() * 256);
    const cut = base.subarray(0, base.length - Math.floor(rand() * 8));
    for (const fn of [() => decodeFrame(cut, { basis }), () => decodeMsgpack(cut), () => decodeMessage(cut, { basis })]) {
      try {
        fn();
      } catch (e) {
        if (!(e instanceof ProtocolError)) throw e;
      }
    }
  }
});
