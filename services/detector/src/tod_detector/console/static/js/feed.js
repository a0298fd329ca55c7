// The alert feed: the REST filters (vehicle, kind, severity, status, lifecycle), newest first, updated live.
import { clear, fmtTime, h, KINDS, LIFECYCLES, SEVERITIES, STATUSES } from "./dom.js";

export const MAX_FEED = 200;

export function lifecycleOf(a) {
  return (a && a.lifecycle) || { state: "open", silenced_by: [], audit: [] };
}

export function matches(a, f) {
  return (!f.vehicle_id || a.vehicle_id === f.vehicle_id) && (!f.kind || a.kind === f.kind)
    && (!f.severity || a.severity === f.severity) && (!f.status || a.status === f.status)
    && (!f.lifecycle || lifecycleOf(a).state === f.lifecycle);
}

export function newestFirst(a, b) {
  const d = Date.parse(b.updated_at || b.starts_at) - Date.parse(a.updated_at || a.starts_at);
  return d || (a.id < b.id ? 1 : a.id > b.id ? -1 : 0);
}

function select(name, label, values, current, onChange) {
  const id = `filter-${name}`;
  const sel = h("select", { id, name, onchange: (e) => onChange(name, e.target.value) },
    h("option", { value: "", text: "any" }), values.map((v) => h("option", { value: v, text: v })));
  sel.value = current || "";
  return h("label", { for: id }, label, sel);
}

export function alertRow(a, isNew = false) {
  const li = h("li", { "data-id": a.id, class: isNew ? "new" : null });
  fillRow(li, a);
  return li;
}

export function fillRow(li, a) {
  const lc = lifecycleOf(a);
  const silenced = Array.isArray(lc.silenced_by) && lc.silenced_by.length > 0;
  li.dataset.version = `${a.updated_at}|${lc.state}|${(lc.audit || []).length}|${silenced}`;
  const label = `${a.severity} ${a.kind} on ${a.vehicle_id}, ${a.status}, ${lc.state}${silenced ? ", silenced" : ""}: ${a.summary}`;
  clear(li).append(h("a", { href: `#/alerts/${encodeURIComponent(a.id)}`, "aria-label": label },
    h("span", { class: `sev ${a.severity}`, text: a.severity }),
    h("span", {}, h("strong", { text: a.kind }), " ", h("span", { class: "muted", text: a.vehicle_id }),
      h("span", { class: `tag ${a.status}`, text: a.status }),
      lc.state !== "open" ? h("span", { class: `tag ${lc.state}`, text: lc.state }) : null,
      silenced ? h("span", { class: "tag silenced", text: "silenced" }) : null),
    h("span", { class: "when", text: fmtTime(a.starts_at) }),
    h("span", { class: "sum", text: a.summary })));
}

export class Feed {
  constructor({ filters, vehicles, onFilter, onOlder }) {
    this.filters = filters;
    this.vehicles = vehicles;
    this.onFilter = onFilter;
    this.onOlder = onOlder;
    this.limit = MAX_FEED;
    this.cursor = null;
    this.rows = new Map();
    this.root = null;
    this.list = null;
    this.count = null;
    this.notice = null;
  }

  render(panel, alerts) {
    const change = (name, value) => { this.filters[name] = value; this.onFilter(); };
    const vid = h("input", { id: "filter-vehicle_id", name: "vehicle_id", list: "vehicle-ids", placeholder: "any",
      autocomplete: "off", spellcheck: "false", value: this.filters.vehicle_id || "" });
    vid.addEventListener("change", (e) => change("vehicle_id", e.target.value.trim()));
    vid.addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); change("vehicle_id", vid.value.trim()); } });
    this.datalist = h("datalist", { id: "vehicle-ids" });
    this.list = h("ul", { class: "feed", id: "feed", "aria-label": "Alerts, newest first" });
    this.count = h("span", { class: "muted", "aria-live": "polite" });
    this.notice = h("div", { class: "notice", hidden: true, role: "status" });
    this.older = h("button", { type: "button", text: "Load older alerts", hidden: !this.cursor, onclick: () => {
      this.limit += 100;
      this.onOlder(this.cursor);
    } });
    this.rows = new Map();
    this.root = h("div", {},
      h("div", { class: "feed-head" }, h("h2", { tabindex: -1, text: "Alerts" }), this.count),
      h("form", { class: "filters", "aria-label": "Alert filters", onsubmit: (e) => e.preventDefault() },
        h("label", { for: "filter-vehicle_id", class: "wide" }, "Vehicle", vid), this.datalist,
        select("kind", "Kind", KINDS, this.filters.kind, change),
        select("severity", "Severity", SEVERITIES, this.filters.severity, change),
        select("status", "Status", STATUSES, this.filters.status, change),
        select("lifecycle", "Lifecycle", LIFECYCLES, this.filters.lifecycle, change),
        h("label", {}, "\u00a0", h("button", { type: "button", text: "Clear filters", onclick: () => {
          for (const k of Object.keys(this.filters)) this.filters[k] = "";
          this.onFilter(true);
        } }))),
      this.notice, this.list, h("div", { class: "actions" }, this.older));
    clear(panel).append(this.root);
    this.update(alerts, new Set());
  }

  setCursor(cursor) {
    this.cursor = cursor || null;
    if (this.older) this.older.hidden = !this.cursor;
  }

  setNotice(text) {
    if (!this.notice) return;
    this.notice.hidden = !text;
    this.notice.textContent = text || "";
  }

  update(alerts, fresh) {
    if (!this.list || !this.list.isConnected) return;
    const shown = [...alerts.values()].filter((a) => matches(a, this.filters)).sort(newestFirst).slice(0, this.limit);
    const keep = new Set(shown.map((a) => a.id));
    for (const [id, li] of this.rows) if (!keep.has(id)) { li.remove(); this.rows.delete(id); }
    shown.forEach((a, i) => {
      let li = this.rows.get(a.id);
      if (!li) {
        li = alertRow(a, fresh.has(a.id));
        this.rows.set(a.id, li);
      } else {
        const lc = lifecycleOf(a);
        const v = `${a.updated_at}|${lc.state}|${(lc.audit || []).length}|${(lc.silenced_by || []).length > 0}`;
        if (li.dataset.version !== v) {
          const focused = li.contains(document.activeElement);
          fillRow(li, a);
          if (fresh.has(a.id)) li.classList.add("new");
          if (focused) li.querySelector("a").focus();
        }
      }
      const at = this.list.children[i];
      if (at !== li) this.list.insertBefore(li, at || null);
    });
    this.count.textContent = shown.length ? `${shown.length} shown` : "";
    const none = Object.values(this.filters).some(Boolean) ? "No alert matches the filters." : "No alert stored yet.";
    const empty = ["No alert matches the filters.", "No alert stored yet."];
    if (!shown.length && !this.list.childElementCount) {
      this.setNotice(this.notice.textContent && !empty.includes(this.notice.textContent) ? this.notice.textContent : none);
    } else if (empty.includes(this.notice.textContent)) {
      this.setNotice("");
    }
    if (this.datalist) {
      const ids = [...this.vehicles.keys()].sort();
      if (this.datalist.childElementCount !== ids.length) {
        clear(this.datalist).append(...ids.slice(0, 1000).map((v) => h("option", { value: v })));
      }
    }
  }
}
