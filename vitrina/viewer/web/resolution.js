// Dynamic resolution scaling: the fraction of the view's pixels that are ray-marched, adjusted so
// that the frame time holds a target (11.1 ms = 90 fps on a headset). A march's cost is about
// proportional to its pixels, i.e. to scale^2, so a slow frame shrinks the scale by the square root
// of the ratio, at most 15% per frame so one hiccup does not halve the resolution. Frame times come
// from frame intervals, which vsync holds at the target whenever there is headroom, so a frame on
// time grows the scale by a small step: the scale settles just below where frames start to drop.

export class DynamicResolution {
  // start: the first frame's scale (before any frame time is known), max unless given
  constructor(targetMs, { min = 0.2, max = 1, fixed = null, start = max } = {}) {
    this.targetMs = targetMs;
    this.min = min;
    this.max = max;
    this.fixed = fixed; // a number: no scaling, always this scale
    this.scale = fixed ?? Math.min(Math.max(start, min), max);
    this.frameMs = 0; // smoothed frame time
  }

  // frameMs: the time between the last two frames; returns the scale for the next one
  update(frameMs) {
    this.frameMs = this.frameMs ? 0.8 * this.frameMs + 0.2 * frameMs : frameMs;
    if (this.fixed === null) {
      const onTime = this.frameMs <= 1.05 * this.targetMs;
      const factor = onTime ? 1.02 : Math.max(Math.sqrt(this.targetMs / this.frameMs), 0.85);
      this.scale = Math.min(Math.max(this.scale * factor, this.min), this.max);
    }
    return this.scale;
  }
}
