// The gallery's slide viewer: OpenSeadragon (from npm at install time: `make viewer`, shipped in the package as
// /static/vendor/openseadragon/) reading a capture's pyramid as Deep Zoom tiles (GET /captures/{id}/slide.dzi).
// OpenSeadragon does the panning, wheel and pinch zoom, double-tap zoom, the overview minimap (its navigator) and
// the tile loading; this class adds what a slide needs on top: an overlay canvas for the measure tools and a scale
// bar in µm from the capture's µm/px, and the view in the capture's own level-0 pixels (toImage, toScreen, scale).
// A tap (no drag) is handed to onTap in level-0 image pixels; a mouse click never zooms (clicks measure).
"use strict";

class TileViewer {
  constructor(container) {
    this.el = container; this.info = null; this.osd = null; this.onTap = null; this.onDraw = null;
    this.umPerPx = () => null;  // the scale bar's µm per level-0 pixel (the gallery sets it)
    this.loaded = 0; this.loadedByLevel = new Map(); this._animating = false; this._raf = 0;
    this.missing = typeof OpenSeadragon === "undefined";
    if (this.missing) {
      const msg = document.createElement("div"); msg.className = "viewer-missing";
      msg.textContent = "The slide viewer (OpenSeadragon) is not installed in this copy of RetroScope: run " +
        "'make viewer' (or 'make install') in the checkout, then reload.";
      container.append(msg);
      return;
    }
    this.osd = OpenSeadragon({
      element: container, prefixUrl: "/static/vendor/openseadragon/images/",
      showNavigationControl: false,  // our own +/−/fit buttons, big enough for a finger
      showNavigator: true, navigatorPosition: "BOTTOM_RIGHT", navigatorSizeRatio: 0.22, navigatorAutoFade: false,
      navigatorBackground: "#111", navigatorBorderColor: "#555", navigatorDisplayRegionColor: "#ff0",
      visibilityRatio: 1, constrainDuringPan: true,  // the slide cannot be pushed off the screen
      minZoomImageRatio: 0.8, maxZoomPixelRatio: 8, animationTime: 0.25, springStiffness: 12, zoomPerScroll: 1.4,
      gestureSettingsMouse: { clickToZoom: false, dblClickToZoom: true, scrollToZoom: true },
      gestureSettingsTouch: { clickToZoom: false, dblClickToZoom: true, pinchToZoom: true, flickEnabled: true },
      gestureSettingsPen: { clickToZoom: false, dblClickToZoom: true },
      immediateRender: false, blendTime: 0, crossOriginPolicy: false,
      // a tap is a press that does not move: on a loaded Pi the release can be handled well after 300 ms
      // (OpenSeadragon's default), and a measure tap was then dropped as "not quick"
      clickTimeThreshold: 1000,
    });
    this.cv = document.createElement("canvas"); this.cv.className = "viewer-overlay";
    this.g = this.cv.getContext("2d");
    this.osd.canvas.append(this.cv);  // above the tiles, below the navigator; takes no input
    const redraw = () => this.requestDraw();
    this.osd.addHandler("update-viewport", () => {
      if (this._rehome) { this._rehome = false; this._vp.goHome(true); }
      redraw();
    });
    // OpenSeadragon keeps the visible width on a resize; a slide shown whole (just opened in a viewer that was
    // hidden, or fitted) stays whole instead, until the user zooms or pans
    this.atHome = false;
    this.osd.addHandler("resize", () => { if (this.atHome && this.info) this._rehome = true; redraw(); });
    for (const ev of ["canvas-drag", "canvas-scroll", "canvas-pinch", "canvas-double-click"]) {
      this.osd.addHandler(ev, () => { this.atHome = false; });
    }
    this.osd.addHandler("animation-start", () => { this._animating = true; });
    this.osd.addHandler("animation-finish", () => { this._animating = false; redraw(); });
    this.osd.addHandler("tile-loaded", (e) => {
      this.loaded++;
      const ours = this._maxDzi - e.tile.level;  // DZI counts from one pixel, our pyramid from full resolution
      this.loadedByLevel.set(ours, (this.loadedByLevel.get(ours) || 0) + 1);
      redraw();
    });
    this.osd.addHandler("canvas-click", (e) => {
      if (!e.quick || !this.info) return;
      const [ix, iy] = this.toImage(e.position.x, e.position.y);
      if (this.onTap && ix >= 0 && iy >= 0 && ix < this.info.width && iy < this.info.height) this.onTap(ix, iy);
    });
  }
  // a local capture: its pyramid's levels (GET /captures/{id}/tiles) and its Deep Zoom tiles
  async open(captureId) {
    this.close();  // nothing of the previous slide (its info, its tile count) while this one's info loads
    const info = await api("GET", `/captures/${captureId}/tiles`);
    return this.openDzi(info, `${API}/captures/${captureId}/slide.dzi`);
  }
  // any pyramid the server offers as Deep Zoom (a local capture, a PACS slide): info = {width, height, levels}
  openDzi(info, dziUrl) {
    this.close();
    this.info = info;
    if (this.missing) return Promise.resolve();
    this._maxDzi = Math.ceil(Math.log2(Math.max(info.width, info.height, 1)));
    this.osd.forceResize();  // the viewer was hidden until now: its home view must fit the size it has now
    return new Promise((resolve, reject) => {
      const ok = () => { this.osd.removeHandler("open-failed", bad); this.fit(true); resolve(); };
      const bad = (e) => { this.osd.removeHandler("open", ok); reject(new Error(`the slide did not open: ${e.message}`)); };
      this.osd.addOnceHandler("open", ok); this.osd.addOnceHandler("open-failed", bad);
      this.osd.open(dziUrl);
    });
  }
  close() {
    this.info = null; this.loaded = 0; this.loadedByLevel = new Map();
    if (this.osd) this.osd.close();
    this.requestDraw();
  }
  resize() { if (this.osd) this.osd.forceResize(); }
  get _vp() { return this.osd.viewport; }
  // at rest: no animation running and none asked for (a zoom's target is set at the gesture, its animation
  // starts only on the next frame)
  get settled() {
    const v = this.osd && this._vp;
    if (!v) return true;
    return !this._animating && v.zoomSpring.isAtTargetValue() && v.centerSpringX.isAtTargetValue() &&
      v.centerSpringY.isAtTargetValue();
  }
  // screen (CSS) px per level-0 image px, as shown now
  get scale() { return this.info && this.osd ? this._vp.viewportToImageZoom(this._vp.getZoom(true)) : 1; }
  get fitScale() { return this.info && this.osd ? this._vp.viewportToImageZoom(this._vp.getHomeZoom()) : 1; }
  get ox() { return this.toScreen(0, 0)[0]; }
  get oy() { return this.toScreen(0, 0)[1]; }
  // our pyramid level (0 = full resolution) that matches the zoom: the coarsest with ≥ 1 image px per screen px
  get level() {
    if (!this.info) return 0;
    const k = Math.floor(Math.log2(1 / this.scale) + 1e-9);
    return Math.min(Math.max(k, 0), this.info.levels.length - 1);
  }
  fit(immediately = false) {
    if (!this.osd || !this.info) return;
    this.osd.forceResize(); this._vp.goHome(immediately); this.atHome = true;
  }
  zoomBy(f, cx, cy) {
    if (!this.osd || !this.info) return;
    this.atHome = false;
    const at = cx === undefined ? undefined : this._vp.pointFromPixel(new OpenSeadragon.Point(cx, cy), true);
    this._vp.zoomBy(f, at); this._vp.applyConstraints();
  }
  toImage(sx, sy) {
    const p = this._vp.viewerElementToImageCoordinates(new OpenSeadragon.Point(sx, sy));
    return [p.x, p.y];
  }
  toScreen(ix, iy) {
    const p = this._vp.imageToViewerElementCoordinates(new OpenSeadragon.Point(ix, iy));
    return [p.x, p.y];
  }
  requestDraw() { if (!this._raf) this._raf = requestAnimationFrame(() => { this._raf = 0; this.draw(); }); }
  draw() {
    if (!this.osd) return;
    const r = this.osd.container.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(r.width)), h = Math.max(1, Math.round(r.height));
    if (this.cv.width !== Math.round(w * dpr) || this.cv.height !== Math.round(h * dpr)) {
      this.cv.width = Math.round(w * dpr); this.cv.height = Math.round(h * dpr);
    }
    const g = this.g;
    g.setTransform(dpr, 0, 0, dpr, 0, 0); g.clearRect(0, 0, w, h);
    if (!this.info) return;
    this._scaleBar(g, h);
    if (this.onDraw) this.onDraw(g);
  }
  // bottom left: the longest 1-2-5 length in µm that fits in about 140 screen px, from image px × µm/px
  _scaleBar(g, h) {
    const upp = this.umPerPx();
    if (!upp) return;
    const umPerScreenPx = upp / this.scale, target = 140 * umPerScreenPx;
    const exp = Math.floor(Math.log10(target));
    let nice = Math.pow(10, exp);
    for (const m of [2, 5, 10]) if (m * Math.pow(10, exp) <= target) nice = m * Math.pow(10, exp);
    const px = nice / umPerScreenPx, x = 12, y = h - 14;
    const label = nice >= 1000 ? `${+(nice / 1000).toPrecision(3)} mm` : `${+nice.toPrecision(3)} µm`;
    g.fillStyle = "rgba(0,0,0,.55)"; g.fillRect(x - 6, y - 22, px + 12, 30);
    g.fillStyle = "#fff"; g.fillRect(x, y, px, 4); g.fillRect(x, y - 5, 2, 9); g.fillRect(x + px - 2, y - 5, 2, 9);
    g.font = "bold 13px sans-serif"; g.textBaseline = "bottom"; g.fillText(label, x, y - 3);
    this.scaleBarUm = nice;
  }
}
