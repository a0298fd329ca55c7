// The fleet map as SVG: the city grid and each vehicle's route and intersections from its mission GeoJSON, the
// vehicles moving live, coloured by their worst firing alert. Local metres (equirectangular around the first
// origin seen); markers are drawn in screen pixels (scaled with the zoom) so they stay readable.
import { clear, s, MANEUVER } from "./dom.js";

const R = 6371008.8;
const RAD = Math.PI / 180;

export class FleetMap {
  constructor(svg, { onSelect, onDrawn } = {}) {
    this.svg = svg;
    this.onSelect = onSelect || (() => {});
    this.onDrawn = onDrawn || (() => {});
    this.layers = {
      grid: svg.querySelector("#layer-grid"), routes: svg.querySelector("#layer-routes"),
      inter: svg.querySelector("#layer-intersections"), veh: svg.querySelector("#layer-vehicles"),
    };
    this.origin = null;
    this.missions = new Map();  // vid -> {mission_id, route: [[x, y]], inters: [...], grid}
    this.vehicles = new Map();  // vid -> {item, el, x, y}
    this.selected = null;
    this.bounds = null;
    this.view = null;  // [x, y, w, h] in SVG units (y flipped)
    this.userView = false;
    this.alertPin = null;
    this.bindInput();
    new ResizeObserver(() => this.rescale()).observe(svg);
  }

  project(lon, lat) {
    if (!this.origin) this.origin = { lon, lat, k: Math.cos(lat * RAD) };
    const o = this.origin;
    return [(lon - o.lon) * RAD * R * o.k, (lat - o.lat) * RAD * R];
  }

  extend(x, y) {
    const b = this.bounds || { x0: x, x1: x, y0: y, y1: y };
    const grown = !this.bounds || x < b.x0 || x > b.x1 || y < b.y0 || y > b.y1;
    b.x0 = Math.min(b.x0, x); b.x1 = Math.max(b.x1, x); b.y0 = Math.min(b.y0, y); b.y1 = Math.max(b.y1, y);
    this.bounds = b;
    return grown;
  }

  // -- missions -------------------------------------------------------------------------------------------
  setMission(vid, doc) {
    const feats = doc && Array.isArray(doc.features) ? doc.features : [];
    const route = feats.find((f) => f && f.geometry && f.geometry.type === "LineString");
    if (!route || !Array.isArray(route.geometry.coordinates)) return;
    const props = route.properties || {};
    if (props.origin && Number.isFinite(props.origin.lon) && Number.isFinite(props.origin.lat)) {
      this.project(props.origin.lon, props.origin.lat);  // fixes the map's origin if it is the first
    }
    let grown = false;
    const pts = route.geometry.coordinates.filter((c) => Array.isArray(c) && c.length >= 2)
      .map(([lon, lat]) => this.project(lon, lat));
    for (const [x, y] of pts) grown = this.extend(x, y) || grown;
    const inters = feats.filter((f) => f && f.geometry && f.geometry.type === "Point" && f.properties)
      .map((f) => {
        const [x, y] = this.project(f.geometry.coordinates[0], f.geometry.coordinates[1]);
        return { x, y, id: String(f.properties.id || ""), maneuver: String(f.properties.maneuver || ""),
          eta_s: f.properties.eta_s, window_s: f.properties.window_s };
      });
    const m = { mission_id: props.mission_id || (doc.properties || {}).mission_id || "", route: pts, inters, grid: null };
    const g = props.grid;
    if (g && props.origin && Number.isInteger(g.nx) && Number.isInteger(g.ny) && Number.isFinite(g.block_m)
        && g.nx <= 200 && g.ny <= 200) {
      const [ox, oy] = this.project(props.origin.lon, props.origin.lat);
      m.grid = { ox, oy, nx: g.nx, ny: g.ny, b: g.block_m };
      grown = this.extend(ox, oy) || grown;
      grown = this.extend(ox + (g.nx - 1) * g.block_m, oy + (g.ny - 1) * g.block_m) || grown;
    }
    else if (props.origin && Number.isFinite(props.origin.lon) && Number.isFinite(props.origin.lat)) {
      m.grid = this.inferGrid(props.origin, pts);  // a mission without its grid: the streets its route shows
    }
    this.missions.set(vid, m);
    this.drawMission(vid, m);
    if (grown && !this.userView) this.fit();
  }

  drawMission(vid, m) {
    for (const layer of [this.layers.routes, this.layers.inter]) {
      const old = layer.querySelector(`[data-vid="${CSS.escape(vid)}"]`);
      if (old) old.remove();
    }
    if (m.grid) this.drawGrid(m.grid);
    const d = m.route.map(([x, y], i) => `${i ? "L" : "M"}${x.toFixed(1)},${(-y).toFixed(1)}`).join("");
    this.layers.routes.append(s("path", { class: `route${vid === this.selected ? " selected" : ""}`, d,
      "data-vid": vid, "vector-effect": "non-scaling-stroke", "stroke-width": vid === this.selected ? 4 : 2.5 }));
    const g = s("g", { "data-vid": vid, class: "inters" });
    for (const it of m.inters) {
      const node = s("g", { class: "inter-g", "data-x": it.x, "data-y": it.y });
      node.append(s("circle", { class: "inter", r: 4, "stroke-width": 1.5 }),
        s("title", { text: `${vid} ${it.id}: ${MANEUVER[it.maneuver] || it.maneuver}, eta ${it.eta_s} s` }));
      const label = s("text", { class: "inter-label", x: 6, y: -6, "font-size": 11, "stroke-width": 3,
        text: `${it.id} ${it.maneuver}` });
      node.append(label);
      g.append(node);
    }
    this.layers.inter.append(g);
    this.rescale();
  }

  // The street lattice a route lies on (its vertices are grid nodes at multiples of one block length from the
  // mission's origin), merged with the other routes on the same lattice; null when the route is not on one.
  inferGrid(origin, pts) {
    const [ox, oy] = this.project(origin.lon, origin.lat);
    const lens = [];
    for (let k = 1; k < pts.length; k++) {
      const d = Math.hypot(pts[k][0] - pts[k - 1][0], pts[k][1] - pts[k - 1][1]);
      if (d > 5) lens.push(d);
    }
    if (!lens.length) return null;
    lens.sort((a, b) => a - b);
    const b = lens[0];
    if (!(b >= 10 && b <= 2000)) return null;
    let [i0, i1, j0, j1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const [x, y] of pts) {
      const i = Math.round((x - ox) / b);
      const j = Math.round((y - oy) / b);
      if (Math.hypot(x - ox - i * b, y - oy - j * b) > 0.05 * b) return null;
      [i0, i1, j0, j1] = [Math.min(i0, i), Math.max(i1, i), Math.min(j0, j), Math.max(j1, j)];
    }
    const key = `${ox.toFixed(0)},${oy.toFixed(0)},${b.toFixed(1)}`;
    this.lattices = this.lattices || new Map();
    const l = this.lattices.get(key) || { i0, i1, j0, j1 };
    [l.i0, l.i1, l.j0, l.j1] = [Math.min(l.i0, i0), Math.max(l.i1, i1), Math.min(l.j0, j0), Math.max(l.j1, j1)];
    this.lattices.set(key, l);
    if (l.i1 - l.i0 > 200 || l.j1 - l.j0 > 200) return null;
    const old = this.layers.grid.querySelector(`[data-lattice="${key}"]`);
    if (old) old.remove();
    return { ox: ox + l.i0 * b, oy: oy + l.j0 * b, nx: l.i1 - l.i0 + 1, ny: l.j1 - l.j0 + 1, b, lattice: key };
  }

  drawGrid(grid) {
    const key = `${grid.ox.toFixed(0)},${grid.oy.toFixed(0)},${grid.nx},${grid.ny},${grid.b}`;
    if (this.layers.grid.querySelector(`[data-key="${key}"]`)) return;
    if (!grid.lattice && this.layers.grid.childElementCount > 8) return;  // many identical cities: one is enough
    const g = s("g", { "data-key": key, "data-lattice": grid.lattice || null });
    const { ox, oy, nx, ny, b } = grid;
    for (let i = 0; i < nx; i++) {
      g.append(s("line", { class: "street", x1: ox + i * b, x2: ox + i * b, y1: -oy, y2: -(oy + (ny - 1) * b),
        "vector-effect": "non-scaling-stroke", "stroke-width": 7 }));
    }
    for (let j = 0; j < ny; j++) {
      g.append(s("line", { class: "street", x1: ox, x2: ox + (nx - 1) * b, y1: -(oy + j * b), y2: -(oy + j * b),
        "vector-effect": "non-scaling-stroke", "stroke-width": 7 }));
    }
    this.layers.grid.append(g);
  }

  // -- vehicles -------------------------------------------------------------------------------------------
  updateVehicles(items) {
    let grown = false;
    const seen = new Set();
    for (const it of items) {
      if (!it || typeof it.vehicle_id !== "string") continue;
      seen.add(it.vehicle_id);
      let v = this.vehicles.get(it.vehicle_id);
      if (!v) {
        v = { item: it, el: this.vehicleElement(it.vehicle_id), x: NaN, y: NaN };
        this.vehicles.set(it.vehicle_id, v);
      }
      v.item = it;
      const p = it.position;
      if (p && Number.isFinite(p.lat) && Number.isFinite(p.lon)) {
        [v.x, v.y] = this.project(p.lon, p.lat);
        grown = this.extend(v.x, v.y) || grown;
        if (!v.el.isConnected) this.layers.veh.append(v.el);
      }
      this.styleVehicle(v);
    }
    for (const [vid, v] of this.vehicles) {
      if (!seen.has(vid)) { v.el.remove(); this.vehicles.delete(vid); }
    }
    if (grown && !this.userView) this.fit(); else this.placeAll();
    const drawn = this.layers.veh.childElementCount;
    this.onDrawn(drawn);
    return drawn;
  }

  vehicleElement(vid) {
    const g = s("g", { class: "veh ok", tabindex: 0, role: "button", "data-vid": vid });
    g.append(s("circle", { class: "halo", r: 13, "stroke-width": 2.5, fill: "none" }),
      s("path", { class: "body", d: "M12,0 L-6,-7 L-2,0 L-6,7 Z", "stroke-width": 1 }),
      s("circle", { class: "body", r: 5.5, "stroke-width": 1 }),
      s("text", { class: "veh-label", x: 10, y: 14, "font-size": 12, "stroke-width": 3, text: vid }));
    const pick = () => this.onSelect(vid);
    g.addEventListener("click", pick);
    g.addEventListener("keydown", (e) => {
      if (e.key === "Enter" || e.key === " ") { e.preventDefault(); pick(); }
    });
    return g;
  }

  styleVehicle(v) {
    const it = v.item;
    const state = it.stale ? "stale" : (it.severity || (it.alerts_firing > 0 ? "warning" : "ok"));
    const cls = `veh ${state}${it.vehicle_id === this.selected ? " selected" : ""}`;
    if (v.el.getAttribute("class") !== cls) v.el.setAttribute("class", cls);
    const speed = Number.isFinite(it.speed_mps) ? `${it.speed_mps.toFixed(1)} m/s` : "speed unknown";
    const alerts = it.alerts_firing ? `${it.alerts_firing} alert(s) firing, worst ${it.severity || "unknown"}`
      : "no alert firing";
    v.el.setAttribute("aria-label", `${it.vehicle_id}: ${speed}, ${alerts}${it.stale ? ", telemetry stale" : ""}`);
  }

  placeAll() {
    const u = this.unit();
    const labels = this.vehicles.size <= 12;
    for (const v of this.vehicles.values()) {
      if (!Number.isFinite(v.x)) continue;
      const hd = Number.isFinite(v.item.heading_deg) ? v.item.heading_deg : 0;
      v.el.setAttribute("transform", `translate(${v.x.toFixed(1)},${(-v.y).toFixed(1)}) scale(${u.toFixed(4)})`);
      const body = v.el.querySelector("path.body");
      body.setAttribute("transform", `rotate(${(-hd).toFixed(1)})`);
      const label = v.el.querySelector("text");
      label.style.display = labels || v.item.vehicle_id === this.selected ? "" : "none";
    }
  }

  select(vid) {
    this.selected = vid;
    for (const p of this.layers.routes.children) {
      const on = p.dataset.vid === vid;
      p.classList.toggle("selected", on);
      p.setAttribute("stroke-width", on ? 4 : 2.5);
      if (on) this.layers.routes.append(p);  // on top
    }
    for (const v of this.vehicles.values()) this.styleVehicle(v);
    this.rescale();
  }

  pinAlert(alert) {
    if (this.alertPin) { this.alertPin.remove(); this.alertPin = null; }
    const loc = alert && alert.location;
    if (!loc || !Number.isFinite(loc.lat) || !Number.isFinite(loc.lon)) return;
    const [x, y] = this.project(loc.lon, loc.lat);
    this.alertPin = s("circle", { class: "alert-pin", cx: x, cy: -y, r: 12, "data-x": x, "data-y": y,
      "stroke-width": 2, "vector-effect": "non-scaling-stroke" });
    this.layers.veh.before(this.alertPin);
    this.rescale();
  }

  // -- view -----------------------------------------------------------------------------------------------
  unit() {
    const w = this.svg.clientWidth || 800;
    const h = this.svg.clientHeight || 600;
    if (!this.view) return 1;
    return Math.max(this.view[2] / w, this.view[3] / h);
  }

  setView(v) {
    this.view = v;
    this.svg.setAttribute("viewBox", v.map((x) => x.toFixed(1)).join(" "));
    this.rescale();
  }

  rescale() {
    const u = this.unit();
    const showAll = this.missions.size <= 4;
    for (const g of this.layers.inter.children) {
      const on = showAll || g.dataset.vid === this.selected;
      g.style.display = on ? "" : "none";
      if (!on) continue;
      for (const node of g.children) {
        node.setAttribute("transform", `translate(${(+node.dataset.x).toFixed(1)},${(-node.dataset.y).toFixed(1)}) scale(${u.toFixed(4)})`);
      }
    }
    if (this.alertPin) this.alertPin.setAttribute("r", (12 * u).toFixed(2));
    this.placeAll();
  }

  fit() {
    if (!this.bounds) return;
    const b = this.bounds;
    const w = Math.max(b.x1 - b.x0, 100);
    const h = Math.max(b.y1 - b.y0, 100);
    const m = 0.06 * Math.max(w, h) + 20;
    this.userView = false;
    this.setView([b.x0 - m - (w < 100 ? (100 - w) / 2 : 0), -b.y1 - m - (h < 100 ? (100 - h) / 2 : 0), w + 2 * m, h + 2 * m]);
  }

  zoom(f, cx, cy) {
    if (!this.view) return;
    const [x, y, w, h] = this.view;
    const px = cx === undefined ? x + w / 2 : cx;
    const py = cy === undefined ? y + h / 2 : cy;
    this.userView = true;
    this.setView([px - (px - x) * f, py - (py - y) * f, w * f, h * f]);
  }

  pan(dx, dy) {
    if (!this.view) return;
    const [x, y, w, h] = this.view;
    this.userView = true;
    this.setView([x + dx * w, y + dy * h, w, h]);
  }

  bindInput() {
    this.svg.addEventListener("keydown", (e) => {
      if (e.target !== this.svg) return;
      const k = { ArrowLeft: [-0.1, 0], ArrowRight: [0.1, 0], ArrowUp: [0, -0.1], ArrowDown: [0, 0.1] }[e.key];
      if (k) { e.preventDefault(); this.pan(...k); }
      else if (e.key === "+" || e.key === "=") { e.preventDefault(); this.zoom(0.8); }
      else if (e.key === "-") { e.preventDefault(); this.zoom(1.25); }
      else if (e.key === "0") { e.preventDefault(); this.fit(); }
    });
    this.svg.addEventListener("wheel", (e) => {
      if (!this.view) return;
      e.preventDefault();
      const r = this.svg.getBoundingClientRect();
      const [x, y, w, h] = this.view;
      const u = this.unit();
      const cx = x + w / 2 + (e.clientX - r.left - r.width / 2) * u;
      const cy = y + h / 2 + (e.clientY - r.top - r.height / 2) * u;
      this.zoom(e.deltaY > 0 ? 1.15 : 1 / 1.15, cx, cy);
    }, { passive: false });
  }

  clear() {
    for (const l of Object.values(this.layers)) clear(l);
  }
}
