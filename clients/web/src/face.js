// A simple drawn face of the selected character, from the stream's face channel: the 52
// ARKit blendshape weights (codec.js ARKIT_NAMES) and the eye rotations. Eyes (irises
// follow the eye yaw and pitch), upper lids (blinks, squint, wide), brows (inner and outer
// raise, lowering), mouth (jaw open, smile and frown corners, stretch, funnel and pucker,
// lips pressed). A picture to see expressions, blinks and speech by, not a face model.

import { ARKIT_NAMES } from "./codec.js";

const IDX = Object.fromEntries(ARKIT_NAMES.map((n, i) => [n, i]));

export class FaceView {
  /** @param {HTMLCanvasElement} canvas */
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    /** @type {Record<string, number> | null} the weights drawn last, by name */
    this.weights = null;
    this.eyes = null;
    this.draw(null, null);
  }

  /**
   * Draw the face of one character.
   * @param {Float32Array | number[] | null} w 52 weights in ARKIT_NAMES order (null: neutral)
   * @param {Float32Array | number[] | null} eyes left yaw, left pitch, right yaw, right pitch
   */
  draw(w, eyes) {
    const g = (name) => (w ? w[IDX[name]] : 0);
    this.weights = w ? Object.fromEntries(ARKIT_NAMES.map((n, i) => [n, w[i]])) : null;
    this.eyes = eyes ? Array.from(eyes) : null;
    const { ctx, canvas } = this;
    const W = canvas.width;
    const H = canvas.height;
    ctx.clearRect(0, 0, W, H);
    const cx = W / 2;
    ctx.lineCap = "round";
    // head
    ctx.fillStyle = "#f0d2b4";
    ctx.strokeStyle = "#7a5a44";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.ellipse(cx, H * 0.52, W * 0.36, H * 0.44, 0, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    // the picture is drawn facing the viewer: the character's left is on the right
    for (const side of ["Left", "Right"]) {
      const s = side === "Left" ? 1 : -1;
      const ex = cx + s * W * 0.15;
      const ey = H * 0.42;
      const rx = W * 0.075;
      const ry = H * 0.05 * (1 + 0.5 * g(`eyeWide${side}`));
      ctx.fillStyle = "#fff";
      ctx.beginPath();
      ctx.ellipse(ex, ey, rx, ry, 0, 0, 2 * Math.PI);
      ctx.fill();
      // iris: yaw + toward the character's left (the picture's right), pitch + up
      const e = side === "Left" ? 0 : 2;
      const yaw = eyes ? eyes[e] : 0;
      const pitch = eyes ? eyes[e + 1] : 0;
      ctx.fillStyle = "#3b5f8a";
      ctx.beginPath();
      ctx.arc(ex + (yaw / 0.52) * rx * 0.55, ey - (pitch / 0.45) * ry * 0.55, rx * 0.42, 0, 2 * Math.PI);
      ctx.fill();
      // upper lid: closes with the blink, lowers with a squint
      const close = Math.min(1, 0.08 + g(`eyeBlink${side}`) + 0.35 * g(`eyeSquint${side}`));
      ctx.save();
      ctx.beginPath();
      ctx.ellipse(ex, ey, rx, ry, 0, 0, 2 * Math.PI);
      ctx.clip();
      ctx.fillStyle = "#e2bc9a";
      ctx.fillRect(ex - rx, ey - ry, rx * 2, ry * 2 * close);
      ctx.strokeStyle = "#5a3f30";
      ctx.beginPath();
      ctx.moveTo(ex - rx, ey - ry + ry * 2 * close);
      ctx.lineTo(ex + rx, ey - ry + ry * 2 * close);
      ctx.stroke();
      ctx.restore();
      ctx.strokeStyle = "#5a3f30";
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.ellipse(ex, ey, rx, ry, 0, 0, 2 * Math.PI);
      ctx.stroke();
      // brow: inner end near the middle, outer end away from it
      const inner = g("browInnerUp") - g(`browDown${side}`);
      const outer = g(`browOuterUp${side}`) - 0.5 * g(`browDown${side}`);
      const by = ey - ry - H * 0.05;
      ctx.strokeStyle = "#4a3022";
      ctx.lineWidth = 4;
      ctx.beginPath();
      ctx.moveTo(ex - s * rx * 1.1, by - inner * H * 0.06);
      ctx.lineTo(ex + s * rx * 1.2, by - outer * H * 0.06);
      ctx.stroke();
    }
    // mouth
    const my = H * 0.72;
    const narrow = 0.45 * g("mouthPucker") + 0.35 * g("mouthFunnel");
    const halfW = W * 0.14 * (1 + 0.35 * (g("mouthStretchLeft") + g("mouthStretchRight")) / 2 + 0.25 * (g("mouthSmileLeft") + g("mouthSmileRight")) / 2 - narrow);
    const lift = (side) => (g(`mouthSmile${side}`) - g(`mouthFrown${side}`)) * H * 0.05;
    const open = Math.max(0, g("jawOpen") - 0.6 * g("mouthClose")) * H * 0.13 + 0.3 * (g("mouthLowerDownLeft") + g("mouthLowerDownRight")) * H * 0.02;
    const pressed = (g("mouthPressLeft") + g("mouthPressRight")) / 2;
    const lx = cx - halfW; // the character's right corner (picture's left)
    const rx2 = cx + halfW;
    ctx.fillStyle = "#7a2630";
    ctx.strokeStyle = "#9c4a4a";
    ctx.lineWidth = 3 - pressed * 1.5;
    ctx.beginPath();
    ctx.moveTo(lx, my - lift("Right"));
    ctx.quadraticCurveTo(cx, my - open * 0.25 - H * 0.01, rx2, my - lift("Left"));
    ctx.quadraticCurveTo(cx, my + open * 1.4 + H * 0.01, lx, my - lift("Right"));
    ctx.closePath();
    if (open > 1) ctx.fill();
    ctx.stroke();
    if (g("tongueOut") > 0.1) {
      ctx.fillStyle = "#d0606a";
      ctx.beginPath();
      ctx.ellipse(cx, my + open * 0.8, halfW * 0.35, H * 0.03 * g("tongueOut") + 2, 0, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
}
