"use strict";
// The patch painter's page (affordance_ros/gui/web.py), as the desktop painter: the image
// with its patch grid (the server sends every cell's box), left-drag marks, right-drag
// erases, n / p save the image and move to the next / previous one, q saves and stops.
// Saving replaces the rater's rows of that image on the server.
(() => {
  const SVG = "http://www.w3.org/2000/svg";
  const { token, $, message, call, reply, showImage, frame } = affordance;
  let state = null;       // the image on screen, as the server sent it
  let marked = [];        // one bool a patch, row-major
  let dirty = false;      // marks changed since the last save
  let stroke = null;      // true: marking, false: erasing, null: no button down
  let busy = false;

  function setControls() {
    const open = state !== null && !busy;
    for (const id of ["previous", "next", "quit"]) $(id).disabled = !open;
    document.body.dataset.busy = busy ? "1" : "";
  }

  function showStatus() {
    const count = marked.filter(Boolean).length;
    const saved = state.marked !== "" && !dirty ? "saved" : "unsaved";
    $("count").textContent = `${count} patches marked graspable (${saved})`;
  }

  function render(next) {
    state = next;
    marked = next.marked ? [...next.marked].map((c) => c === "1")
      : new Array(next.rows * next.cols).fill(false);
    dirty = false;
    document.body.dataset.index = next.index;
    $("rater").textContent = next.rater;
    $("where").textContent = `image ${next.index + 1} / ${next.count}: ${next.image}`;
    const view = $("view");
    frame(view, $("picture"), next.width, next.height);
    const group = $("cells");
    group.replaceChildren();
    next.cells.forEach(([x, y, w, h], k) => {
      const rect = document.createElementNS(SVG, "rect");
      for (const [name, value] of Object.entries({ x, y, width: w, height: h,
        "stroke-width": 0.7, "vector-effect": "non-scaling-stroke" })) {
        rect.setAttribute(name, value);
      }
      rect.dataset.cell = k;
      rect.classList.toggle("marked", marked[k]);
      group.append(rect);
    });
    showStatus();
    setControls();
    const index = next.index;
    view.dataset.loaded = "";
    showImage(`/api/paint/image/${index}`, $("picture"), () => state.index === index)
      .then((ok) => { if (ok && state.index === index) view.dataset.loaded = String(index); });
  }

  async function request(method, path, body) {
    busy = true;
    setControls();
    try {
      const response = await call(method, path, body);
      const out = await reply(response);
      if (!response.ok && response.status !== 401 && response.status !== 403) {
        message(out.error || `error ${response.status}`, true);
      }
      return response.ok ? out : null;
    } finally {
      busy = false;
      setControls();
    }
  }

  async function load(index) {
    const next = await request("GET", "/api/paint/state" +
                               (index === undefined ? "" : `?index=${index}`));
    if (next) render(next);
    return next;
  }

  async function save() {
    const saved = await request("POST", "/api/paint/save",
      { index: state.index, marked: marked.map((m) => (m ? "1" : "0")).join("") });
    if (saved) {
      state.marked = saved.marked;
      dirty = false;
      showStatus();
    }
    return saved !== null;
  }

  // Save this image, then show the one ``step`` away (staying put at either end).
  async function move(step) {
    if (busy || state === null || !await save()) return;
    const target = Math.min(Math.max(state.index + step, 0), state.count - 1);
    message("");
    if (target !== state.index) await load(target);
  }

  async function quit() {
    if (busy || state === null || !await save()) return;
    state = null;
    setControls();
    message("saved: you can close this page (open it again to go on)");
  }

  function paint(event) {
    const cell = document.elementFromPoint(event.clientX, event.clientY);
    if (stroke === null || state === null || !cell || cell.dataset.cell === undefined) return;
    const k = Number(cell.dataset.cell);
    if (marked[k] !== stroke) {
      marked[k] = stroke;
      cell.classList.toggle("marked", stroke);
      dirty = true;
      showStatus();
    }
  }

  const view = $("view");
  view.classList.add("painting");
  view.addEventListener("contextmenu", (event) => event.preventDefault());
  view.addEventListener("pointerdown", (event) => {
    if (event.button !== 0 && event.button !== 2) return;
    event.preventDefault();
    stroke = event.button === 0;
    paint(event);
  });
  view.addEventListener("pointermove", paint);
  window.addEventListener("pointerup", () => { stroke = null; });
  document.addEventListener("keydown", (event) => {
    if (event.repeat || event.ctrlKey || event.altKey || event.metaKey) return;
    const action = { n: () => move(1), p: () => move(-1), q: quit }[event.key];
    if (action) { event.preventDefault(); action(); }
  });
  $("previous").addEventListener("click", () => move(-1));
  $("next").addEventListener("click", () => move(1));
  $("quit").addEventListener("click", quit);
  window.addEventListener("beforeunload", (event) => { if (dirty) event.preventDefault(); });

  setControls();
  if (token) load();
})();
