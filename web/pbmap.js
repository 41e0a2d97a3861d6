// The PB map: the trained p_k of the active model's trials (dots, labelled), and the online
// p (a ring) with its recent trajectory (a line), on the first two components of p. What
// was drawn, and where, is left on the canvas's data attributes (`data-trained`,
// `data-trained-xy`, `data-online`, `data-online-xy`, in canvas pixels) for tests to read.

const COLORS = { grid: "#26303a", axis: "#5d6b78", trained: "#4fa3ff", label: "#c9d3dc", online: "#ff9f43", trail: "#ff9f4399" };

/** Draws `{trained: [{trial, p}], trajectory: [[..]], p: [..]}` on `canvas`. */
export function drawPbMap(canvas, data) {
  const dpr = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || canvas.width, cssH = canvas.clientHeight || canvas.height;
  if (canvas.width !== Math.round(cssW * dpr) || canvas.height !== Math.round(cssH * dpr)) {
    canvas.width = Math.round(cssW * dpr);
    canvas.height = Math.round(cssH * dpr);
  }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, cssW, cssH);
  const trained = (data.trained || []).filter((t) => t.p && t.p.length >= 2);
  const trail = (data.trajectory || []).filter((p) => p && p.length >= 2).slice(-200);
  const p = data.p && data.p.length >= 2 ? data.p : null;
  canvas.dataset.trained = String(trained.length);
  const pts = trained.map((t) => t.p).concat(trail, p ? [p] : []);
  g.font = "12px system-ui, sans-serif";
  if (!pts.length) {
    g.fillStyle = COLORS.label;
    g.fillText(data.model ? "p has fewer than two components" : "no model is active", 16, 24);
    canvas.dataset.online = "";
    canvas.dataset.onlineXy = "";
    return;
  }
  let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  // Equal scales on both axes, padded, never degenerate.
  const span = Math.max(x1 - x0, y1 - y0, 0.1) * 1.25;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const m = 28, w = cssW - 2 * m, h = cssH - 2 * m, s = Math.min(w, h) / span;
  const X = (x) => cssW / 2 + (x - cx) * s;
  const Y = (y) => cssH / 2 - (y - cy) * s;
  // Grid through p = 0 when it is in view, else a frame.
  g.strokeStyle = COLORS.grid; g.lineWidth = 1;
  g.strokeRect(m / 2, m / 2, cssW - m, cssH - m);
  g.strokeStyle = COLORS.axis;
  g.beginPath();
  if (X(0) > m / 2 && X(0) < cssW - m / 2) { g.moveTo(X(0), m / 2); g.lineTo(X(0), cssH - m / 2); }
  if (Y(0) > m / 2 && Y(0) < cssH - m / 2) { g.moveTo(m / 2, Y(0)); g.lineTo(cssW - m / 2, Y(0)); }
  g.stroke();
  g.fillStyle = COLORS.axis;
  g.fillText("p₁", cssW - m / 2 - 16, cssH - m / 2 - 6);
  g.fillText("p₂", m / 2 + 6, m / 2 + 14);
  canvas.dataset.trainedXy = JSON.stringify(trained.map((t) => [Math.round(X(t.p[0]) * dpr), Math.round(Y(t.p[1]) * dpr)]));
  for (const t of trained) {
    g.fillStyle = COLORS.trained;
    g.beginPath(); g.arc(X(t.p[0]), Y(t.p[1]), 5, 0, 2 * Math.PI); g.fill();
    g.fillStyle = COLORS.label;
    const label = t.trial.length > 18 ? t.trial.slice(0, 17) + "…" : t.trial;
    const tx = Math.min(X(t.p[0]) + 8, cssW - g.measureText(label).width - 4);
    g.fillText(label, tx, Y(t.p[1]) - 7);
  }
  if (trail.length > 1) {
    g.strokeStyle = COLORS.trail; g.lineWidth = 2;
    g.beginPath();
    trail.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
    if (p) g.lineTo(X(p[0]), Y(p[1]));
    g.stroke();
  }
  if (p) {
    const [px, py] = [X(p[0]), Y(p[1])];
    g.fillStyle = COLORS.online;
    g.beginPath(); g.arc(px, py, 4, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = COLORS.online; g.lineWidth = 2;
    g.beginPath(); g.arc(px, py, 8, 0, 2 * Math.PI); g.stroke();
    canvas.dataset.online = JSON.stringify(p.slice(0, 2));
    canvas.dataset.onlineXy = JSON.stringify([Math.round(px * dpr), Math.round(py * dpr)]);
  }
}
