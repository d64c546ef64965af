// Comparing runs: several jobs' metric overlaid (#/compare), a group as its IQM with the bootstrap band and
// its seeds thin behind (#/groups/<id>), a sweep's trials ranked with the objective against each
// hyperparameter (#/sweeps/<id>), and the lists of groups and sweeps.

import * as api from "./api.js";
import { color, themedAxes } from "./charts.js";

const uPlot = window.uPlot;
const PALETTE = ["#2563eb", "#dc2626", "#16a34a", "#9333ea", "#ea580c", "#0891b2", "#ca8a04", "#db2777"];

// One chart of several lines, each on its own timesteps (aligned with uPlot.join); `band`: the indexes
// of two lines to fill between. Returns the uPlot instance (for destroy()).
export function overlay(parent, { id, title, lines, band = null, points = false }) {
  const figure = document.createElement("figure");
  figure.className = "chart";
  figure.id = id;
  const caption = document.createElement("figcaption");
  caption.textContent = title;
  const holder = document.createElement("div");
  figure.append(caption, holder);
  parent.append(figure);
  const tables = lines.map((line) => [line.x, line.y]);
  const data = tables.length ? uPlot.join(tables) : [[]];
  const series = [{ label: "x" }, ...lines.map((line, i) => ({
    label: line.label, stroke: line.stroke || PALETTE[i % PALETTE.length], width: line.width ?? 2, spanGaps: true,
    ...(points ? { paths: () => null, points: { show: true, size: 7 } } : { points: { show: false } }),
  }))];
  const options = {
    width: Math.max(holder.clientWidth || parent.clientWidth || 600, 280), height: 260,
    scales: { x: { time: false } }, series,
    axes: themedAxes(),
    bands: band ? [{ series: [band[0] + 1, band[1] + 1], fill: color("--band", "rgba(37,99,235,0.15)") }] : [],
  };
  const plot = new uPlot(options, data, holder);
  figure.dataset.lines = String(lines.length);
  const resize = new ResizeObserver(() => plot.setSize({ width: Math.max(holder.clientWidth, 280), height: 260 }));
  resize.observe(holder);
  return { destroy: () => { resize.disconnect(); plot.destroy(); } };
}

const numbers = (values) => values.map((v) => (v === null || v === undefined ? null : Number(v)));

export async function comparePage(h, show, leave, query) {
  const ids = (query.get("jobs") || "").split(",").filter(Boolean);
  const kind = query.get("kind") || "episode";
  const metric = query.get("metric") || "return";
  const kindSelect = h("select", { id: "compare-kind", "aria-label": "Metric kind" },
    ["episode", "eval", "train"].map((k) => h("option", { value: k, selected: k === kind }, k)));
  // The metrics these jobs report of the chosen kind (from each one's first metric of that kind).
  const metricSelect = h("select", { id: "compare-metric", "aria-label": "Metric" },
    h("option", { value: metric, selected: true }, metric));
  const fillMetrics = async (chosenKind) => {
    const firsts = await Promise.all(ids.map((id) => api.get(`/jobs/${id}/metrics`, { kind: chosenKind, limit: 1 })
      .catch(() => ({ data: [] }))));
    const names = [...new Set(firsts.flatMap((page) => (page.data.length ? Object.keys(page.data[0].values) : [])))]
      .sort();
    const keep = names.includes(metricSelect.value) ? metricSelect.value : names[0];
    metricSelect.replaceChildren(...(names.length ? names : [metric]).map((name) =>
      h("option", { value: name, selected: name === keep }, name)));
    metricSelect.dataset.loaded = chosenKind;
  };
  kindSelect.addEventListener("change", () => fillMetrics(kindSelect.value));
  fillMetrics(kind);
  const picker = h("form", { class: "filters", onsubmit: (event) => {
    event.preventDefault();
    location.hash = `#/compare?jobs=${ids.join(",")}&kind=${kindSelect.value}&metric=${encodeURIComponent(metricSelect.value)}`;
  } }, kindSelect, metricSelect, h("button", { type: "submit" }, "Show"));
  const section = h("section", {}, h("h1", {}, `Compare ${ids.length} jobs: ${metric} (${kind})`), picker);
  show(section);
  const series = await Promise.all(ids.map((id) => api.get(`/jobs/${id}/series`, { kind, metric, max_points: 2000 })));
  const chart = overlay(section, { id: "chart-compare", title: metric,
                                   lines: series.map((s, i) => ({ label: ids[i], x: s.timestep, y: s.value })) });
  leave.push(chart.destroy);
  section.append(h("ul", {}, ids.map((id) => h("li", {}, h("a", { href: `#/jobs/${id}` }, id)))));
}

export async function groupPage(h, show, leave, groupId, query) {
  const metric = query.get("metric") || "eval_return_mean";
  const kind = query.get("kind") || "eval";
  const group = await api.get(`/groups/${groupId}`, { metric, kind, points: 200 });
  const curve = group.curves && group.curves[metric];
  const section = h("section", {},
    h("h1", {}, group.name || group.id, " ", h("span", { class: "hint" }, group.state)),
    h("p", { class: "hint" }, `${group.job.agent} on ${group.job.env}, seeds ${group.seeds.join(", ")}`,
      group.pack > 1 ? `, packed ${group.pack} per worker` : ""),
    h("p", { id: "group-status" }, Object.entries(group.status).filter(([, n]) => n).map(([s, n]) => `${n} ${s}`)
      .join(", ")));
  show(section);
  const seeds = await Promise.all(group.job_ids.map((id) => api.get(`/jobs/${id}/series`, { kind, metric,
                                                                                          max_points: 500 })));
  const muted = color("--muted", "#94a3b8");
  const lines = [];
  if (curve) {
    lines.push({ label: "IQM", x: curve.timestep, y: numbers(curve.iqm), width: 3 },
               { label: "IQM 95% CI high", x: curve.timestep, y: numbers(curve.iqm_ci_high), width: 0 },
               { label: "IQM 95% CI low", x: curve.timestep, y: numbers(curve.iqm_ci_low), width: 0 },
               { label: "mean", x: curve.timestep, y: numbers(curve.mean), width: 1, stroke: PALETTE[1] });
  }
  seeds.forEach((s, i) => lines.push({ label: `seed ${group.seeds[i]}`, x: s.timestep, y: s.value, width: 1,
                                       stroke: muted }));
  const chart = overlay(section, { id: "chart-group", title: `${metric}: IQM over seeds with its 95% bootstrap CI`,
                                   lines, band: curve ? [1, 2] : null });
  leave.push(chart.destroy);
  if (curve && curve.note) section.append(h("p", { class: "hint" }, curve.note));
  const rows = (group.final ? group.final.seeds : []).map((row) => h("tr", {},
    h("td", {}, h("a", { href: `#/jobs/${row.job_id}` }, row.seed)), h("td", {}, row.status),
    h("td", { class: "num" }, row.final_eval_return ?? "—"), h("td", { class: "num" }, row.best_eval_return ?? "—"),
    h("td", { class: "num" }, row.steps_to_solve ?? "—")));
  section.append(h("h2", {}, "Seeds"), h("div", { class: "table-wrap" }, h("table", { id: "group-seeds" },
    h("thead", {}, h("tr", {}, ["Seed", "Status", "Final eval", "Best eval", "Steps to solve"]
      .map((t) => h("th", { scope: "col" }, t)))), h("tbody", {}, rows))));
}

export async function sweepPage(h, show, leave, sweepId) {
  const sweep = await api.get(`/sweeps/${sweepId}`);
  const objective = sweep.request.objective || {};
  const section = h("section", {},
    h("h1", {}, sweep.name || sweep.id, " ", h("span", { class: "hint" }, sweep.status)),
    h("p", { class: "hint" }, `objective: ${objective.aggregate} of ${objective.metric} (${objective.mode}) over `,
      `each trial's seeds; ${Object.entries(sweep.trial_counts).map(([s, n]) => `${n} ${s}`).join(", ")}`));
  show(section);
  const names = Object.keys(sweep.request.space || {});
  const rows = sweep.trials.map((t, rank) => h("tr", { dataset: { trial: t.number } },
    h("td", { class: "num" }, t.state === "complete" ? rank + 1 : "—"), h("td", { class: "num" }, t.number),
    h("td", {}, t.state), h("td", { class: "num" }, t.objective === null ? "—" : Number(t.objective).toFixed(2)),
    h("td", {}, JSON.stringify(t.hyperparameters)),
    h("td", {}, t.group_id ? h("a", { href: `#/groups/${t.group_id}` }, t.group_id) : t.error || "")));
  section.append(h("div", { class: "table-wrap" }, h("table", { id: "sweep-trials" },
    h("thead", {}, h("tr", {}, ["Rank", "Trial", "State", "Objective", "Hyperparameters", "Group"]
      .map((t) => h("th", { scope: "col" }, t)))), h("tbody", {}, rows))));
  const charts = h("div", { class: "charts" });
  section.append(h("h2", {}, "Objective against each hyperparameter"), charts);
  const done = sweep.trials.filter((t) => t.objective !== null);
  for (const name of names) {
    const values = done.map((t) => t.hyperparameters[name]);
    const categorical = values.some((v) => typeof v !== "number");
    const levels = categorical ? [...new Set(values.map((v) => JSON.stringify(v)))] : [];
    const pairs = done.map((t, i) => [categorical ? levels.indexOf(JSON.stringify(values[i])) : values[i], t.objective])
      .sort((a, b) => a[0] - b[0]);
    const title = categorical ? `${name} (${levels.map((l, i) => `${i}: ${l}`).join(", ")})` : name;
    const chart = overlay(charts, { id: `chart-sweep-${name}`, title, points: true,
                                    lines: [{ label: "objective", x: pairs.map((p) => p[0]), y: pairs.map((p) => p[1]) }] });
    leave.push(chart.destroy);
  }
}

export async function listPage(h, show, what) {
  const page = await api.get(`/${what}`, { limit: 100 });
  const rows = page.data.map((item) => h("tr", {},
    h("td", {}, h("a", { href: `#/${what}/${item.id}` }, item.name || item.id)),
    h("td", {}, what === "groups" ? item.state : item.status),
    h("td", {}, what === "groups" ? `${item.job.agent} on ${item.job.env}` : `${item.request.job.agent} on ${item.request.job.env}`),
    h("td", {}, what === "groups" ? `${item.seeds.length} seeds` : `${item.trials.length} trials`)));
  show(h("section", {}, h("h1", {}, what === "groups" ? "Groups" : "Sweeps"),
    h("div", { class: "table-wrap" }, h("table", { id: `${what}-list` }, h("tbody", {}, rows))),
    page.data.length ? "" : h("p", { class: "hint" }, `No ${what} yet.`)));
}
