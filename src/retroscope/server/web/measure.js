// Measure on an image: distance (2 taps), angle (3 taps, the vertex in the middle) and area (a polygon, one
// tap per vertex). Points are in IMAGE pixels (the caller maps taps through the image's own transform);
// lengths are image pixels × the calibrated µm/px, never screen pixels.
"use strict";

class Measure {
  constructor(result, umPerPx) {
    this.result = result; this.umPerPx = umPerPx; this.active = false; this.mode = "distance";
    this.points = []; this.um = null; this.deg = null; this.um2 = null; this.perimeterUm = null; this.redraw = null;
  }
  toggle(on) {
    this.active = on === undefined ? !this.active : on;
    this.clear();
  }
  setMode(mode) { this.mode = mode; this.clear(); }
  clear() {
    this.points = []; this.um = this.deg = this.um2 = this.perimeterUm = null;
    this.result.textContent = this.active ? this.hint() : "";
    if (this.redraw) this.redraw();
  }
  hint() {
    return { distance: "tap two points", angle: "tap three points (vertex second)", area: "tap the corners" }[this.mode];
  }
  add(x, y) {
    const max = { distance: 2, angle: 3, area: Infinity }[this.mode];
    if (this.points.length >= max) this.points = [];
    this.points.push([x, y]);
    this.compute();
    if (this.redraw) this.redraw();
  }
  compute() {
    const p = this.points, upp = this.umPerPx();
    const unit = (px) => (upp ? `${(px * upp).toFixed(1)} µm` : `${px.toFixed(0)} px`);
    this.um = this.deg = this.um2 = this.perimeterUm = null;
    let text;
    if (this.mode === "distance") {
      if (p.length < 2) text = "tap the second point";
      else {
        const px = Math.hypot(p[1][0] - p[0][0], p[1][1] - p[0][1]);
        this.um = upp ? px * upp : null;
        text = upp ? `${this.um.toFixed(1)} µm (${px.toFixed(0)} px)` : `${px.toFixed(0)} px (no µm/px calibration)`;
      }
    } else if (this.mode === "angle") {
      if (p.length < 3) text = p.length === 1 ? "tap the vertex" : "tap the third point";
      else {
        // angles need no scale, but the image pixels must be square (they are: one µm/px per capture)
        const a = Math.atan2(p[0][1] - p[1][1], p[0][0] - p[1][0]), b = Math.atan2(p[2][1] - p[1][1], p[2][0] - p[1][0]);
        let d = Math.abs(a - b) * 180 / Math.PI; if (d > 180) d = 360 - d;
        this.deg = d;
        const l1 = Math.hypot(p[0][0] - p[1][0], p[0][1] - p[1][1]), l2 = Math.hypot(p[2][0] - p[1][0], p[2][1] - p[1][1]);
        text = `${d.toFixed(1)}° (arms ${unit(l1)}, ${unit(l2)})`;
      }
    } else {
      if (p.length < 3) text = `${p.length} corner${p.length === 1 ? "" : "s"}: tap more`;
      else {
        let s = 0, per = 0;
        for (let i = 0; i < p.length; i++) {  // shoelace formula on the closed polygon
          const [x0, y0] = p[i], [x1, y1] = p[(i + 1) % p.length];
          s += x0 * y1 - x1 * y0; per += Math.hypot(x1 - x0, y1 - y0);
        }
        const px2 = Math.abs(s) / 2;
        this.um2 = upp ? px2 * upp * upp : null; this.perimeterUm = upp ? per * upp : null;
        text = upp ? `${fmtArea(this.um2)} (perimeter ${this.perimeterUm.toFixed(1)} µm, ${p.length} corners)`
                   : `${px2.toFixed(0)} px² (no µm/px calibration)`;
      }
    }
    this.result.textContent = text;
  }
  // map: image px [x, y] → canvas px [x, y]
  draw(g, map) {
    if (!this.active || !this.points.length) return;
    g.strokeStyle = "#ff0"; g.fillStyle = "#ff0"; g.lineWidth = 2;
    const pts = this.points.map(([x, y]) => map(x, y));
    g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    if (this.mode === "area" && pts.length >= 3) {
      g.closePath(); g.save(); g.globalAlpha = 0.2; g.fill(); g.restore();
    }
    g.stroke();
    for (const [x, y] of pts) { g.beginPath(); g.arc(x, y, 4, 0, 7); g.fill(); }
    const done = this.um !== null || this.deg !== null || this.um2 !== null;
    if (done) {
      const [lx, ly] = pts[pts.length - 1];
      g.font = "bold 14px sans-serif"; g.lineWidth = 3; g.strokeStyle = "rgba(0,0,0,.8)";
      const label = this.result.textContent.split(" (")[0];
      g.strokeText(label, lx + 8, ly - 8); g.fillText(label, lx + 8, ly - 8);
    }
  }
}

function fmtArea(um2) {
  return um2 >= 1e6 ? `${(um2 / 1e6).toFixed(3)} mm²` : `${um2.toFixed(0)} µm²`;
}
