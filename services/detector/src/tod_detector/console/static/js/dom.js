// Small DOM helpers: every text goes through textContent (never innerHTML), so alert data cannot inject markup.
const SVG_NS = "http://www.w3.org/2000/svg";

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  return fill(el, attrs, children);
}

export function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG_NS, tag);
  return fill(el, attrs, children);
}

function fill(el, attrs, children) {
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.setAttribute("class", v);
    else if (k === "text") el.textContent = String(v);
    else if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function clear(el) {
  while (el.firstChild) el.removeChild(el.firstChild);
  return el;
}

export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  return d.toLocaleTimeString([], { hour12: false });
}

export function fmtDateTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  return d.toLocaleString([], { hour12: false });
}

export function fmtNum(x, digits = 1) {
  return typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) : "—";
}

export const MANEUVER = { st: "straight", lt: "left turn", rt: "right turn", ut: "U-turn" };
export const KINDS = [
  "route.wrong_maneuver", "route.off_route", "route.time_window", "integrity.command_mismatch",
  "integrity.stream_gap", "integrity.auth_failure", "integrity.unknown_config", "integrity.config_change",
  "physics.turn_signature", "physics.residual",
];
export const SEVERITIES = ["info", "warning", "critical"];
export const STATUSES = ["firing", "suppressed", "resolved"];
export const LIFECYCLES = ["open", "acknowledged", "resolved"];
export const VEHICLE_ID = /^[A-Za-z0-9_-]{1,64}$/;
