// Line plots of an alert's trace as SVG (no library): time on x, one or more series, thresholds and marks.
import { s } from "./dom.js";

const W = 560;
const M = { l: 46, r: 10, t: 18, b: 20 };

function ticks(lo, hi, n) {
  const span = hi - lo || 1;
  const step0 = span / n;
  const mag = 10 ** Math.floor(Math.log10(step0));
  const step = [1, 2, 2.5, 5, 10].map((f) => f * mag).find((x) => x >= step0) || step0;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(Number(v.toFixed(6)));
  return out;
}

export function linePlot({ title, t, lines, thresholds = [], marks = [], unit = "", height = 130 }) {
  const H = height;
  const finite = (v) => typeof v === "number" && Number.isFinite(v);
  const ys = lines.flatMap((l) => l.values.filter(finite)).concat(thresholds.map((x) => x.value).filter(finite));
  const ts = t.filter(finite);
  const svg = s("svg", { class: "plot", viewBox: `0 0 ${W} ${H}`, role: "img",
    "aria-label": `${title}: ${lines.map((l) => l.label).join(", ")}, t = ${ts.length ? ts[0] : "?"} to ${ts.length ? ts[ts.length - 1] : "?"} s` });
  svg.append(s("title", { text: title }));
  if (!ts.length || !ys.length) {
    svg.append(s("text", { x: W / 2, y: H / 2, "text-anchor": "middle", text: "no data" }));
    return svg;
  }
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (y0 === y1) { y0 -= 1; y1 += 1; }
  const pad = (y1 - y0) * 0.06;
  y0 -= pad; y1 += pad;
  const [t0, t1] = [ts[0], ts[ts.length - 1] === ts[0] ? ts[0] + 1 : ts[ts.length - 1]];
  const X = (v) => M.l + ((v - t0) / (t1 - t0)) * (W - M.l - M.r);
  const Y = (v) => H - M.b - ((v - y0) / (y1 - y0)) * (H - M.t - M.b);
  for (const v of ticks(y0, y1, 4)) {
    svg.append(s("line", { class: "gridl", x1: M.l, x2: W - M.r, y1: Y(v), y2: Y(v) }));
    svg.append(s("text", { x: M.l - 4, y: Y(v) + 3, "text-anchor": "end", text: String(v) }));
  }
  for (const v of ticks(t0, t1, 6)) {
    svg.append(s("text", { x: X(v), y: H - 6, "text-anchor": "middle", text: `${v}` }));
  }
  svg.append(s("line", { class: "axis", x1: M.l, x2: M.l, y1: M.t, y2: H - M.b }));
  svg.append(s("line", { class: "axis", x1: M.l, x2: W - M.r, y1: H - M.b, y2: H - M.b }));
  for (const th of thresholds) {
    if (!finite(th.value) || th.value < y0 || th.value > y1) continue;
    svg.append(s("line", { class: "thr", x1: M.l, x2: W - M.r, y1: Y(th.value), y2: Y(th.value) }));
    svg.append(s("text", { x: W - M.r - 2, y: Y(th.value) - 3, "text-anchor": "end", text: th.label }));
  }
  for (const m of marks) {
    if (!finite(m.t) || m.t < t0 || m.t > t1) continue;
    svg.append(s("line", { class: "mark", x1: X(m.t), x2: X(m.t), y1: M.t, y2: H - M.b }));
    const right = X(m.t) > W - M.r - 60;  // near the right edge: the label goes to the left of its line
    svg.append(s("text", { x: X(m.t) + (right ? -3 : 3), y: M.t + 9, "text-anchor": right ? "end" : "start", text: m.label }));
  }
  let lx = M.l;
  svg.append(s("text", { x: M.l, y: 11, text: unit ? `${title} (${unit})` : title }));
  lx = M.l + 8 + 6.2 * (title.length + (unit ? unit.length + 3 : 0));
  for (const l of lines) {
    let d = "";
    let pen = false;
    l.values.forEach((v, i) => {
      if (!finite(v) || !finite(t[i])) { pen = false; return; }
      d += `${pen ? "L" : "M"}${X(t[i]).toFixed(1)},${Y(v).toFixed(1)}`;
      pen = true;
    });
    svg.append(s("path", { class: "s", d, stroke: l.color, "stroke-dasharray": l.dash || null }));
    svg.append(s("text", { x: lx, y: 11, fill: l.color, style: `fill:${l.color}`, text: `— ${l.label}` }));
    lx += 16 + 6.2 * (l.label.length + 2);
  }
  return svg;
}

// The plots of an evidence.trace: {t_sim, series: {name: [...]}, threshold: {name: value}, marks: {label: t}}.
export function tracePlots(trace) {
  const t = Array.isArray(trace.t_sim) ? trace.t_sim : [];
  const S = trace.series || {};
  const th = trace.threshold || {};
  const marks = Object.entries(trace.marks || {}).map(([label, v]) => ({ label, t: v }));
  const out = [];
  const group = (title, unit, specs, thresholds = []) => {
    const lines = specs.filter(([name]) => Array.isArray(S[name]))
      .map(([name, label, color, dash]) => ({ label, color, dash, values: S[name] }));
    if (lines.length) out.push(linePlot({ title, unit, t, lines, thresholds, marks }));
  };
  group("CUSUM / threshold", "", [["cusum_over_h", "CUSUM/h", "#ff7a7a"]],
    th.cusum_over_h !== undefined ? [{ value: th.cusum_over_h, label: "alarm" }] : []);
  group("Residual score", "", [["residual_score", "score", "#ffb347"]],
    th.residual_score !== undefined ? [{ value: th.residual_score, label: "k" }] : []);
  group("Yaw rate", "deg/s", [["yaw_rate_meas_degps", "measured", "#7cc4ff"],
    ["yaw_rate_pred_degps", "predicted from the operator's command", "#c7b3ff", "5 3"]]);
  group("Steering wheel", "deg", [["steering_sent_deg", "sent by the operator", "#a8e0b5"],
    ["steering_echo_deg", "executed (echo)", "#ffd54f", "5 3"]]);
  group("Speed", "m/s", [["speed_mps", "speed", "#9fb3c8"]]);
  // any other series the detector adds
  const known = new Set(["cusum_over_h", "residual_score", "yaw_rate_meas_degps", "yaw_rate_pred_degps",
    "steering_sent_deg", "steering_echo_deg", "speed_mps"]);
  for (const name of Object.keys(S)) {
    if (!known.has(name) && Array.isArray(S[name])) group(name, "", [[name, name, "#e6edf3"]]);
  }
  return out;
}
