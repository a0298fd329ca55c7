// The alert page (evidence, trace plots, lifecycle actions and audit trail), the vehicle page and the silences.
import { api, ApiError, token } from "./api.js";
import { clear, fmtDateTime, fmtNum, h, KINDS, MANEUVER, SEVERITIES } from "./dom.js";
import { alertRow, lifecycleOf } from "./feed.js";
import { tracePlots } from "./plot.js";

function kv(pairs) {
  return h("dl", { class: "kv" }, pairs.filter(([, v]) => v !== undefined).flatMap(([k, v]) => [
    h("dt", { text: k }), h("dd", {}, v === null || v === "" ? "—" : v)]));
}

function value(v) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "object") return h("pre", { class: "json", text: JSON.stringify(v, null, 2) });
  return String(v);
}

function back() {
  return h("p", {}, h("a", { href: "#/", text: "← Alerts", "aria-label": "Back to the alert feed (Escape)" }));
}

// -- the alert page ---------------------------------------------------------------------------------------
export class AlertView {
  constructor(ctx, id) {
    this.ctx = ctx;
    this.id = id;
    this.alert = null;
    this.gone = false;
  }

  async render(panel) {
    clear(panel).append(back(), h("p", { class: "muted", text: "Loading…" }));
    let a = this.ctx.alerts.get(this.id);
    try {
      a = await api(`/api/v1/alerts/${encodeURIComponent(this.id)}`);
      this.ctx.upsert(a);
    } catch (err) {
      if (this.gone) return;
      if (!a) {
        clear(panel).append(back(), h("h2", { tabindex: -1, text: "Alert not found" }),
          h("p", { text: err instanceof ApiError ? err.message : String(err) }));
        return;
      }
    }
    if (this.gone) return;  // left while the alert was being fetched: never paint over the next view
    this.alert = a;
    this.fields = h("div");
    this.audit = h("div");
    this.title = h("h2", { tabindex: -1 });
    const ack = h("button", { type: "button", class: "primary", text: "Acknowledge",
      onclick: () => this.act("ack", {}) });
    const resolve = h("button", { type: "button", text: "Resolve", onclick: () => this.act("resolve", {}) });
    const silence = h("a", { href: `#/silences?vehicle_id=${encodeURIComponent(a.vehicle_id)}&kind=${encodeURIComponent(a.kind)}`,
      text: "Silence similar…" });
    this.buttons = { ack, resolve };
    const text = h("textarea", { id: "comment-text", rows: 2, maxlength: 2000, style: "width:100%" });
    const comment = h("form", { "aria-label": "Add a comment", onsubmit: (e) => {
      e.preventDefault();
      const t = text.value.trim();
      if (t) this.act("comments", { text: t }).then((ok) => { if (ok) text.value = ""; });
    } }, h("label", { for: "comment-text", text: "Comment" }), text,
    h("div", { class: "actions" }, h("button", { type: "submit", text: "Add comment" })));
    const ev = a.evidence || {};
    const plots = ev.trace && typeof ev.trace === "object" ? tracePlots(ev.trace) : [];
    const rest = Object.entries(ev).filter(([k]) => k !== "trace");
    clear(panel).append(back(), this.title,
      h("div", { class: "actions", role: "group", "aria-label": "Lifecycle actions" }, ack, resolve, silence,
        h("span", { class: "muted", id: "token-hint" })),
      this.fields,
      plots.length ? h("section", { "aria-label": "Trace around the alert" }, h("h3", { text: "Trace around the alert" }),
        h("p", { class: "muted", text: "t_sim in seconds; dashed vertical lines mark the alert's times." }), ...plots) : null,
      h("h3", { text: "Evidence" }),
      rest.length ? kv(rest.map(([k, v]) => [k, value(v)])) : h("p", { class: "muted", text: "none" }),
      h("h3", { text: "Audit trail" }), this.audit, comment);
    this.update(a);
    this.ctx.map.pinAlert(a);
    this.ctx.map.select(a.vehicle_id);
  }

  update(a) {
    if (!a || a.id !== this.id || !this.fields) return;
    this.alert = a;
    const lc = lifecycleOf(a);
    this.title.textContent = a.summary;
    const loc = a.location ? `${a.location.lat.toFixed(6)}, ${a.location.lon.toFixed(6)}` : null;
    clear(this.fields).append(kv([
      ["Severity", h("span", { class: `sev ${a.severity}`, text: a.severity })],
      ["Kind", a.kind],
      ["Vehicle", h("a", { href: `#/vehicles/${encodeURIComponent(a.vehicle_id)}`, text: a.vehicle_id })],
      ["Status", a.status + (a.suppressed_reason ? ` (${a.suppressed_reason})` : "")],
      ["Lifecycle", lc.state + ((lc.silenced_by || []).length ? `, silenced by ${lc.silenced_by.join(", ")}` : "")],
      ["Starts", `${fmtDateTime(a.starts_at)} (t_sim ${fmtNum(a.starts_at_sim, 1)} s)`],
      ["Ends", a.ends_at ? `${fmtDateTime(a.ends_at)} (t_sim ${fmtNum(a.ends_at_sim, 1)} s)` : "—"],
      ["Intersection", a.intersection_id], ["Location", loc],
      ["Expected", a.expected], ["Observed", a.observed],
      ["Occurrences", String(a.occurrences ?? 1)], ["Updated", fmtDateTime(a.updated_at)], ["Id", a.id],
    ]));
    const audit = lc.audit || [];
    clear(this.audit).append(audit.length ? h("ol", { class: "audit" }, audit.map((e) => h("li", {},
      h("strong", { text: e.action }), ` by ${e.actor} at ${fmtDateTime(e.at)}`, e.text ? `: ${e.text}` : "")))
      : h("p", { class: "muted", text: "No action yet." }));
    this.buttons.ack.disabled = lc.state !== "open";
    this.buttons.resolve.disabled = lc.state === "resolved";
    const hint = document.getElementById("token-hint");
    if (hint) hint.textContent = token() ? "" : "(actions ask for the operator token)";
  }

  async act(what, body) {
    if (!token() && !(await this.ctx.askToken())) return false;
    try {
      const a = await api(`/api/v1/alerts/${encodeURIComponent(this.id)}/${what}`, { method: "POST", body });
      this.ctx.upsert(a);
      this.update(a);
      this.ctx.toast(what === "comments" ? "Comment added" : what === "ack" ? "Acknowledged" : "Resolved", true);
      return true;
    } catch (err) {
      this.ctx.failed(err);
      return false;
    }
  }

  leave() { this.gone = true; this.ctx.map.pinAlert(null); }
}

// -- the vehicle page -------------------------------------------------------------------------------------
export class VehicleView {
  constructor(ctx, vid) {
    this.ctx = ctx;
    this.vid = vid;
    this.timer = null;
    this.gone = false;
  }

  async render(panel) {
    this.title = h("h2", { tabindex: -1, text: this.vid });
    this.body = h("div", {}, h("p", { class: "muted", text: "Loading…" }));
    this.alertsList = h("ul", { class: "feed", "aria-label": `Recent alerts of ${this.vid}` });
    clear(panel).append(back(), this.title, this.body, h("h3", { text: "Recent alerts" }), this.alertsList,
      h("p", {}, h("a", { href: "#/", text: `All alerts of ${this.vid}`, onclick: () => this.ctx.filterVehicle(this.vid) })));
    this.ctx.map.select(this.vid);
    await this.refresh();
  }

  async refresh() {
    if (this.gone) return;
    try {
      const st = await api(`/api/v1/vehicles/${encodeURIComponent(this.vid)}`);
      this.draw(st);
    } catch (err) {
      if (err instanceof ApiError && err.status === 404) {
        clear(this.body).append(h("p", { text: "The detector does not know this vehicle (not seen, or forgotten)." }));
      }
    }
    if (!this.gone) this.timer = setTimeout(() => this.refresh(), 1000);
  }

  live(item) {
    if (this.speed && item && item.vehicle_id === this.vid) {
      this.speed.textContent = Number.isFinite(item.speed_mps)
        ? `${item.speed_mps.toFixed(1)} m/s (${(item.speed_mps * 3.6).toFixed(0)} km/h)` : "—";
    }
  }

  draw(st) {
    const p = st.mission_progress || {};
    const mission = this.ctx.missionDoc(this.vid);
    const inters = mission ? mission.features.filter((f) => f.geometry && f.geometry.type === "Point" && f.properties)
      .map((f) => f.properties) : [];
    const next = inters.find((i) => i.id === p.next_intersection_id);
    const pct = p.intersections_total ? Math.round((100 * p.intersections_passed) / p.intersections_total) : 0;
    this.speed = h("span", { text: Number.isFinite(st.speed_mps)
      ? `${st.speed_mps.toFixed(1)} m/s (${(st.speed_mps * 3.6).toFixed(0)} km/h)` : "—" });
    const focusedId = document.activeElement && this.body.contains(document.activeElement) ? document.activeElement.id : null;
    clear(this.body).append(kv([
      ["Speed", this.speed],
      ["Heading", Number.isFinite(st.heading_deg) ? `${st.heading_deg.toFixed(0)}°` : "—"],
      ["Drivetrain", st.config], ["Health", st.health],
      ["Alerts firing", String(st.alerts_firing ?? 0)],
      ["Position", st.position ? `${st.position.lat.toFixed(6)}, ${st.position.lon.toFixed(6)}` : null],
      ["Last telemetry", st.last_seen ? `${fmtDateTime(st.last_seen)} (t_sim ${fmtNum(st.last_seen_sim, 1)} s)` : null],
      ["Mission", st.mission_id],
      ["Next intersection", p.next_intersection_id
        ? `${p.next_intersection_id}${next ? `: ${MANEUVER[next.maneuver] || next.maneuver}, due at t_sim ${next.eta_s} ± ${next.window_s} s` : ""}`
        : (st.mission_id ? "none (route completed)" : null)],
      ["Progress", h("div", {}, h("div", { class: "progress", role: "progressbar", "aria-valuemin": 0,
        "aria-valuemax": p.intersections_total || 0, "aria-valuenow": p.intersections_passed || 0,
        "aria-label": "Intersections passed" }, h("span", { style: `width:${pct}%` })),
      `${p.intersections_passed || 0} of ${p.intersections_total || 0} intersections passed${p.off_route ? " — off route" : ""}`)],
    ]));
    if (inters.length) {
      this.body.append(h("h3", { text: "Intersections" }), h("table", { class: "list" },
        h("thead", {}, h("tr", {}, ["", "Id", "Maneuver", "ETA (t_sim)", "Window"].map((t) => h("th", { scope: "col", text: t })))),
        h("tbody", {}, inters.map((i, k) => h("tr", {},
          h("td", { text: k < (p.intersections_passed || 0) ? "✓" : i.id === p.next_intersection_id ? "→" : "" }),
          h("td", { text: i.id }), h("td", { text: MANEUVER[i.maneuver] || i.maneuver }),
          h("td", { text: `${i.eta_s} s` }), h("td", { text: `± ${i.window_s} s` }))))));
    }
    if (focusedId) { const el = document.getElementById(focusedId); if (el) el.focus(); }
    const latest = st.latest_alerts || [];
    const sig = latest.map((a) => `${a.id}:${a.updated_at}`).join(",");
    if (this.alertsList.dataset.sig !== sig) {
      const had = this.alertsList.contains(document.activeElement);
      this.alertsList.dataset.sig = sig;
      clear(this.alertsList).append(...(latest.length ? latest.map((a) => alertRow(a))
        : [h("li", { class: "empty", text: "No alert." })]));
      if (had) this.alertsList.querySelector("a")?.focus();
    }
  }

  leave() { this.gone = true; clearTimeout(this.timer); }
}

// -- silences ---------------------------------------------------------------------------------------------
const MATCHER_NAMES = ["vehicle_id", "kind", "severity", "intersection_id"];

export class SilencesView {
  constructor(ctx, prefill) {
    this.ctx = ctx;
    this.prefill = prefill;
  }

  async render(panel) {
    this.table = h("div", {}, h("p", { class: "muted", text: "Loading…" }));
    this.matchers = h("div", { role: "group", "aria-label": "Matchers" });
    const entries = [...this.prefill.entries()].filter(([k]) => MATCHER_NAMES.includes(k));
    for (const [k, v] of entries.length ? entries : [["vehicle_id", ""]]) this.addMatcher(k, v);
    const dur = h("select", { id: "silence-duration" }, [["15 minutes", 15], ["1 hour", 60], ["4 hours", 240],
      ["24 hours", 1440]].map(([t, m]) => h("option", { value: m, text: t, selected: m === 60 })));
    const comment = h("input", { id: "silence-comment", required: true, maxlength: 500, style: "width:100%" });
    const form = h("form", { "aria-label": "New silence", onsubmit: (e) => { e.preventDefault(); this.create(dur, comment); } },
      h("h3", { text: "New silence" }),
      h("p", { class: "muted", text: "Alerts that match every matcher are marked silenced until the silence ends; they are still stored and shown." }),
      this.matchers,
      h("div", { class: "actions" }, h("button", { type: "button", text: "Add matcher", onclick: () => this.addMatcher("kind", "") })),
      h("div", { class: "form-grid" }, h("label", { for: "silence-duration", text: "Duration" }), dur,
        h("label", { for: "silence-comment", text: "Comment" }), comment),
      h("div", { class: "actions" }, h("button", { type: "submit", class: "primary", text: "Create silence" })));
    clear(panel).append(back(), h("h2", { tabindex: -1, text: "Silences" }), this.table, form);
    await this.load();
  }

  addMatcher(name, val) {
    const n = this.matchers.childElementCount;
    const nameSel = h("select", { "aria-label": `Matcher ${n + 1} label` }, MATCHER_NAMES.map((m) => h("option", { value: m, text: m })));
    nameSel.value = name;
    const valueIn = h("input", { "aria-label": `Matcher ${n + 1} value`, value: val, list: name === "kind" ? "kinds" : null });
    const regex = h("input", { type: "checkbox", "aria-label": `Matcher ${n + 1} is a regular expression` });
    const equal = h("input", { type: "checkbox", checked: true, "aria-label": `Matcher ${n + 1} must equal (unchecked: must differ)` });
    const row = h("div", { class: "matcher" }, nameSel, valueIn, h("label", {}, regex, " regex"), h("label", {}, equal, " equal"),
      h("button", { type: "button", text: "Remove", "aria-label": `Remove matcher ${n + 1}`, onclick: () => row.remove() }));
    row.read = () => ({ name: nameSel.value, value: valueIn.value.trim(), isRegex: regex.checked, isEqual: equal.checked });
    this.matchers.append(row);
    if (!document.getElementById("kinds")) {
      document.body.append(h("datalist", { id: "kinds" }, [...KINDS, ...SEVERITIES].map((k) => h("option", { value: k }))));
    }
  }

  async load() {
    let items;
    try {
      items = (await api("/api/v1/silences")).items || [];
    } catch (err) {
      clear(this.table).append(h("p", { class: "notice", text: err instanceof ApiError && err.status === 404
        ? "This detector does not serve silences yet." : `Silences unavailable: ${err.message}` }));
      return;
    }
    if (!items.length) {
      clear(this.table).append(h("p", { class: "muted", text: "No silence." }));
      return;
    }
    clear(this.table).append(h("table", { class: "list", "aria-label": "Silences" },
      h("thead", {}, h("tr", {}, ["State", "Matchers", "Ends", "Created by", "Comment", ""].map((t) => h("th", { scope: "col", text: t })))),
      h("tbody", {}, items.map((si) => h("tr", {},
        h("td", { text: (si.status && si.status.state) || "" }),
        h("td", { text: (si.matchers || []).map((m) => `${m.name}${m.isEqual === false ? "!" : ""}${m.isRegex ? "=~" : "="}"${m.value}"`).join(", ") }),
        h("td", { text: fmtDateTime(si.endsAt) }), h("td", { text: si.createdBy || "" }), h("td", { text: si.comment || "" }),
        h("td", {}, si.status && si.status.state !== "expired" ? h("button", { type: "button", class: "danger", text: "Expire",
          "aria-label": `Expire silence ${si.id}`, onclick: () => this.expire(si.id) }) : null))))));
  }

  async create(dur, comment) {
    const matchers = [...this.matchers.children].map((r) => r.read()).filter((m) => m.value);
    if (!matchers.length) { this.ctx.toast("Add at least one matcher with a value"); return; }
    if (!token() && !(await this.ctx.askToken())) return;
    const endsAt = new Date(Date.now() + Number(dur.value) * 60000).toISOString();
    try {
      await api("/api/v1/silences", { method: "POST", body: { matchers, endsAt, comment: comment.value.trim() } });
      this.ctx.toast("Silence created", true);
      comment.value = "";
      await this.load();
    } catch (err) { this.ctx.failed(err); }
  }

  async expire(id) {
    if (!token() && !(await this.ctx.askToken())) return;
    try {
      await api(`/api/v1/silences/${encodeURIComponent(id)}`, { method: "DELETE" });
      this.ctx.toast("Silence expired", true);
      await this.load();
    } catch (err) { this.ctx.failed(err); }
  }

  leave() {}
}
