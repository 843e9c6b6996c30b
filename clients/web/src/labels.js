// Name labels that never overlap: a greedy placement by priority in screen space (no
// three.js here, so that node can test it).

/** Labels shown at most. */
export const LABEL_MAX = 60;

/**
 * Greedy label placement: `items` [{id, x, y, w, h}] (x the centre, y the bottom, CSS
 * pixels) in priority order; each is placed where it is, or else lifted by up to `lifts`
 * label heights, wherever it overlaps none placed before (with `gap` pixels between), at
 * most `max`; the others are left out. Returns the placed items with their box (l, t, r,
 * b) and `lift`.
 */
export function declutter(items, max = LABEL_MAX, gap = 2, lifts = 2) {
  const placed = [];
  const free = (l, t, r, b) => {
    for (const p of placed) if (l < p.r + gap && r + gap > p.l && t < p.b + gap && b + gap > p.t) return false;
    return true;
  };
  for (const it of items) {
    if (placed.length >= max) break;
    // at its place, else lifted by one or two label heights (still above its character)
    for (let k = 0; k <= lifts; k++) {
      const l = it.x - it.w / 2, b = it.y - k * (it.h + gap), t = b - it.h, r = l + it.w;
      if (free(l, t, r, b)) {
        placed.push({ ...it, l, t, r, b, lift: k });
        break;
      }
    }
  }
  return placed;
}

