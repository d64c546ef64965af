// Smoothing of a noisy curve, as TensorBoard draws it: an exponential moving average whose first
// values are debiased (divided by the weight the average has gathered so far), so the line starts at
// the data rather than at zero. weight 0: the raw values; close to 1: very smooth. NaN and infinite
// values are carried through without entering the average.
export function smooth(values, weight) {
  const out = new Array(values.length);
  let last = 0;
  let gathered = 0;
  for (let i = 0; i < values.length; i++) {
    const y = values[i];
    if (!Number.isFinite(y)) {
      out[i] = y;
      continue;
    }
    last = last * weight + (1 - weight) * y;
    gathered = gathered * weight + (1 - weight);
    out[i] = gathered > 0 ? last / gathered : y;
  }
  return out;
}

// The state of a running smoothing, to extend a smoothed line point by point as live points arrive
// (the same numbers as smooth() over the whole series).
export class Smoother {
  constructor(weight) {
    this.weight = weight;
    this.last = 0;
    this.gathered = 0;
  }

  next(y) {
    if (!Number.isFinite(y)) return y;
    this.last = this.last * this.weight + (1 - this.weight) * y;
    this.gathered = this.gathered * this.weight + (1 - this.weight);
    return this.gathered > 0 ? this.last / this.gathered : y;
  }
}
