// Line charts (uPlot, vendored in /static/vendor): a metric's series as GET /jobs/{id}/series gives it,
// then live points appended as the events socket delivers them. A downsampled series is drawn as each
// bucket's mean with its min-max band; `smoothing` adds TensorBoard's moving average with a slider;
// `band` draws a second series (a std) as a band around the first.

import { Smoother, smooth } from "./smoothing.js";

const uPlot = window.uPlot;

// A colour of the page's theme (style.css), so charts follow the light and the dark one.
export function color(name, fallback) {
  return getComputedStyle(document.documentElement).getPropertyValue(name).trim() || fallback;
}

// Both axes in the theme's text and grid colours; the y axis wide enough for numbers like 40,000.
export function themedAxes() {
  const text = color("--text", "#111827");
  const grid = color("--grid", "rgba(127,127,127,0.2)");
  return [{ stroke: text, grid: { stroke: grid } }, { stroke: text, grid: { stroke: grid }, size: 64 }];
}

export function lineChart(parent, { id, title, smoothing = false, band = false }) {
  const holder = document.createElement("figure");
  holder.className = "chart";
  holder.id = id;
  holder.dataset.points = "0";
  const caption = document.createElement("figcaption");
  caption.textContent = title;
  holder.append(caption);
  const canvasHolder = document.createElement("div");
  holder.append(canvasHolder);
  parent.append(holder);

  const x = [];
  const y = [];
  const low = [];
  const high = [];
  let weight = 0.6;
  let smoother = new Smoother(weight);
  let smoothed = [];
  let spread = false; // whether low/high carry a band (downsampled buckets, or mean ± std)

  if (smoothing) {
    const label = document.createElement("label");
    label.className = "smoothing";
    label.textContent = "Smoothing ";
    const slider = document.createElement("input");
    slider.type = "range";
    slider.min = "0";
    slider.max = "0.99";
    slider.step = "0.01";
    slider.value = String(weight);
    slider.id = `${id}-smoothing`;
    const shown = document.createElement("output");
    shown.textContent = weight.toFixed(2);
    slider.addEventListener("input", () => {
      weight = Number(slider.value);
      shown.textContent = weight.toFixed(2);
      resmooth();
      redraw();
    });
    label.append(slider, shown);
    holder.insertBefore(label, canvasHolder);
  }

  const accent = color("--accent", "#2563eb");
  const muted = color("--muted", "#94a3b8");
  const series = [{ label: "timestep" }, { label: smoothing ? "raw" : title, stroke: smoothing ? muted : accent, width: 1 }];
  if (smoothing) series.push({ label: "smoothed", stroke: accent, width: 2 });
  series.push({ label: band ? "+std" : "max", stroke: "transparent", points: { show: false } },
              { label: band ? "-std" : "min", stroke: "transparent", points: { show: false } });
  const upper = series.length - 2;
  const options = {
    width: Math.max(canvasHolder.clientWidth || parent.clientWidth || 600, 280),
    height: 220,
    scales: { x: { time: false } },
    legend: { show: true },
    series,
    bands: [{ series: [upper, upper + 1], fill: color("--band", "rgba(37,99,235,0.15)") }],
    axes: themedAxes(),
  };
  const plot = new uPlot(options, data(), canvasHolder);
  const resize = new ResizeObserver(() => plot.setSize({ width: Math.max(canvasHolder.clientWidth, 280), height: 220 }));
  resize.observe(canvasHolder);

  function data() {
    const columns = [x, y];
    if (smoothing) columns.push(smoothed);
    columns.push(spread ? high : x.map(() => null), spread ? low : x.map(() => null));
    return columns;
  }

  function resmooth() {
    smoothed = smooth(y, weight);
    smoother = new Smoother(weight);
    for (const value of y) smoother.next(value);
  }

  function redraw() {
    plot.setData(data());
    holder.dataset.points = String(x.length);
  }

  return {
    // A series from the API; `std`: the standard deviations of a band chart, on the same timesteps.
    load(first, std) {
      x.length = y.length = low.length = high.length = 0;
      x.push(...first.timestep);
      y.push(...first.value);
      if (band && std) {
        const byStep = new Map(std.timestep.map((t, i) => [t, std.value[i]]));
        spread = true;
        first.timestep.forEach((t, i) => {
          const s = byStep.get(t) ?? 0;
          high.push(first.value[i] + s);
          low.push(first.value[i] - s);
        });
      } else if (first.downsampled) {
        spread = true;
        high.push(...first.max);
        low.push(...first.min);
      } else {
        high.push(...first.value);
        low.push(...first.value);
      }
      holder.dataset.downsampled = String(Boolean(first.downsampled));
      resmooth();
      redraw();
    },
    append(timestep, value, std) {
      x.push(timestep);
      y.push(value);
      high.push(std === undefined ? value : value + std);
      low.push(std === undefined ? value : value - std);
      if (smoothing) smoothed.push(smoother.next(value));
      redraw();
    },
    destroy() {
      resize.disconnect();
      plot.destroy();
    },
  };
}
