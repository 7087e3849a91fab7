// A zoomable, pannable view of a stored image from its tile pyramid (GET /captures/{id}/tiles[/{level}/{col}_{row}.jpg]).
// Mouse: drag to pan, wheel to zoom at the cursor, double-click to zoom in. Touch: one finger pans, two pinch.
// A tap (no drag) is handed to onTap in level-0 image pixels. Each frame draws the coarsest level under the
// level that matches the zoom, so there is never a blank while finer tiles load.
"use strict";

class TileViewer {
  constructor(canvas) {
    this.cv = canvas; this.g = canvas.getContext("2d");
    this.info = null; this.base = null; this.tiles = new Map(); this.scale = 1; this.ox = 0; this.oy = 0;
    this.level = 0; this.onTap = null; this.onDraw = null; this.pointers = new Map(); this.loaded = 0;
    this._raf = 0; this._drag = null;
    canvas.addEventListener("pointerdown", (e) => this._down(e));
    canvas.addEventListener("pointermove", (e) => this._move(e));
    ["pointerup", "pointercancel"].forEach((t) => canvas.addEventListener(t, (e) => this._up(e)));
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); const [x, y] = this._xy(e);
      this.zoomBy(Math.pow(1.0015, -e.deltaY), x, y); }, { passive: false });
    canvas.addEventListener("dblclick", (e) => { const [x, y] = this._xy(e); this.zoomBy(2, x, y); });
    window.addEventListener("resize", () => this.info && this.resize());
  }
  async open(captureId) {
    this.close();
    const info = await api("GET", `/captures/${captureId}/tiles`);
    this.base = `${API}/captures/${captureId}/tiles`; this.info = info;
    this.resize(); this.fit();
  }
  close() { this.info = null; this.tiles = new Map(); this.loaded = 0; }
  resize() {
    const r = this.cv.getBoundingClientRect();
    this.cv.width = Math.max(1, Math.round(r.width)); this.cv.height = Math.max(1, Math.round(r.height));
    this.requestDraw();
  }
  get fitScale() { return Math.min(this.cv.width / this.info.width, this.cv.height / this.info.height); }
  fit() {
    this.scale = this.fitScale;
    this.ox = (this.cv.width - this.info.width * this.scale) / 2; this.oy = (this.cv.height - this.info.height * this.scale) / 2;
    this.requestDraw();
  }
  zoomBy(f, cx = this.cv.width / 2, cy = this.cv.height / 2) {
    const s = Math.min(Math.max(this.scale * f, this.fitScale / 2), 16);  // up to 16 screen px per image px
    const [ix, iy] = this.toImage(cx, cy);
    this.scale = s; this.ox = cx - ix * s; this.oy = cy - iy * s;
    this.requestDraw();
  }
  toImage(sx, sy) { return [(sx - this.ox) / this.scale, (sy - this.oy) / this.scale]; }
  toScreen(ix, iy) { return [ix * this.scale + this.ox, iy * this.scale + this.oy]; }
  levelFor(scale) {  // the coarsest level that still has at least one image pixel per screen pixel
    const k = Math.floor(Math.log2(1 / scale) + 1e-9);
    return Math.min(Math.max(k, 0), this.info.levels.length - 1);
  }
  requestDraw() { if (!this._raf) this._raf = requestAnimationFrame(() => { this._raf = 0; this.draw(); }); }
  _tile(level, col, row) {
    const key = `${level}/${col}_${row}`;
    let t = this.tiles.get(key);
    if (!t) {
      t = new Image(); t.decoding = "async";
      t.onload = () => { this.loaded++; this.requestDraw(); };
      t.src = `${this.base}/${key}.jpg`;
      this.tiles.set(key, t);
    }
    return t;
  }
  _drawLevel(level, load) {
    const L = this.info.levels[level], d = L.downsample, ts = this.info.tile_size, g = this.g;
    const [x0, y0] = this.toImage(0, 0), [x1, y1] = this.toImage(this.cv.width, this.cv.height);
    const c0 = Math.max(0, Math.floor(x0 / d / ts)), c1 = Math.min(L.cols - 1, Math.floor(x1 / d / ts));
    const r0 = Math.max(0, Math.floor(y0 / d / ts)), r1 = Math.min(L.rows - 1, Math.floor(y1 / d / ts));
    for (let r = r0; r <= r1; r++) for (let c = c0; c <= c1; c++) {
      const t = load ? this._tile(level, c, r) : this.tiles.get(`${level}/${c}_${r}`);
      if (!t || !t.complete || !t.naturalWidth) continue;
      const [sx, sy] = this.toScreen(c * ts * d, r * ts * d);
      g.drawImage(t, sx, sy, t.naturalWidth * d * this.scale, t.naturalHeight * d * this.scale);
    }
  }
  draw() {
    if (!this.info) return;
    const g = this.g;
    g.fillStyle = "#000"; g.fillRect(0, 0, this.cv.width, this.cv.height);
    g.imageSmoothingEnabled = this.scale < 2;  // past 2×, show the pixels as they are
    const top = this.info.levels.length - 1;
    this.level = this.levelFor(this.scale);
    this._drawLevel(top, true);  // the whole image, coarse: shown at once
    for (let k = top - 1; k > this.level; k--) this._drawLevel(k, false);  // what is loaded already
    if (this.level !== top) this._drawLevel(this.level, true);
    if (this.onDraw) this.onDraw(g);
  }
  _xy(e) { const r = this.cv.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
  _down(e) {
    this.cv.setPointerCapture(e.pointerId);
    this.pointers.set(e.pointerId, this._xy(e));
    if (this.pointers.size === 1) this._drag = { start: this._xy(e), moved: false };
    else { this._drag = null; this._pinch = this._pinchState(); }
  }
  _pinchState() {
    const [a, b] = [...this.pointers.values()];
    return { dist: Math.hypot(a[0] - b[0], a[1] - b[1]), mid: [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2] };
  }
  _move(e) {
    if (!this.pointers.has(e.pointerId)) return;
    const prev = this.pointers.get(e.pointerId), cur = this._xy(e);
    this.pointers.set(e.pointerId, cur);
    if (this.pointers.size === 2 && this._pinch) {
      const now = this._pinchState();
      this.ox += now.mid[0] - this._pinch.mid[0]; this.oy += now.mid[1] - this._pinch.mid[1];
      if (this._pinch.dist > 0) this.zoomBy(now.dist / this._pinch.dist, now.mid[0], now.mid[1]);
      this._pinch = now; this.requestDraw();
    } else if (this._drag) {
      if (Math.hypot(cur[0] - this._drag.start[0], cur[1] - this._drag.start[1]) > 6) this._drag.moved = true;
      if (this._drag.moved) { this.ox += cur[0] - prev[0]; this.oy += cur[1] - prev[1]; this.requestDraw(); }
    }
  }
  _up(e) {
    const drag = this._drag;
    this.pointers.delete(e.pointerId);
    if (this.pointers.size < 2) this._pinch = null;
    if (drag && !drag.moved && e.type === "pointerup" && this.onTap) {
      const [ix, iy] = this.toImage(...this._xy(e));
      if (ix >= 0 && iy >= 0 && ix < this.info.width && iy < this.info.height) this.onTap(ix, iy);
    }
    this._drag = null;
  }
}
