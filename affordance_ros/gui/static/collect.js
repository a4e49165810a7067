"use strict";
// The web collector's page (affordance_ros/gui/web.py): draws the rater's current pair as
// the server describes it (image size, the red "1" and blue "2" boxes in image pixels) and
// posts answers. The rater's token is the URL fragment (#TOKEN): it is sent only as a Bearer
// header, never in a URL. An answer names the pair it answers, so a retry or a second click
// is harmless: the server takes one answer per pair.
(() => {
  const SVG = "http://www.w3.org/2000/svg";
  const KEYS = { "1": "1", "2": "2", "k": "skip", "q": "quit" };
  // The desktop collector's marks: 2.5 pt lines, 14 pt bold labels, centred 2 px above the box.
  const LINE_PX = 3.5;
  const LABEL_PX = 19;
  const LABEL_GAP = 2;
  const { token, $, message, call, reply, showImage, frame } = affordance;
  let state = null;       // the last state the server sent
  let busy = false;       // a request is in flight: answers wait for its reply
  let shownPair = "";     // the id of the pair on screen

  async function handle(response) {
    const body = await reply(response);
    if (response.status === 200 || response.status === 409) {
      message(response.status === 409 ? "that pair was no longer yours to answer; here is " +
                                        "your current one" : "");
      render(body);
    } else if (response.status === 401 || response.status === 403) {
      state = null;
      setControls();
    } else {
      message(body.error || `error ${response.status}`, true);
    }
  }

  function render(next) {
    state = next;
    document.body.dataset.status = next.status;
    $("rater").textContent = next.rater;
    const target = next.target;
    $("progress").hidden = target === null;
    if (target !== null) {
      $("progress").max = target;
      $("progress").value = Math.min(next.answered, target);
    }
    $("count").textContent = `${next.answered}${target === null ? "" : " / " + target} ` +
                             `answered, ${next.skipped} skipped`;
    if (next.pair) drawPair(next.pair);
    $("view").style.display = next.pair ? "" : "none";
    $("question").hidden = !next.pair;
    if (next.status === "stopped") {
      message(`stopped: your ${next.answered} answers are saved; continue when you like`);
    } else if (next.status === "done") {
      message(`done: ${next.answered} answers saved, thank you`);
    }
    setControls();
  }

  function drawPair(pair) {
    if (pair.id === shownPair) return;
    shownPair = pair.id;
    const view = $("view");
    view.dataset.pair = pair.id;
    frame(view, $("picture"), pair.width, pair.height);
    const group = $("boxes");
    group.replaceChildren();
    for (const box of pair.boxes) {
      const rect = document.createElementNS(SVG, "rect");
      for (const [name, value] of Object.entries({ x: box.x, y: box.y, width: box.w,
        height: box.h, fill: "none", stroke: box.colour, "stroke-width": LINE_PX,
        "vector-effect": "non-scaling-stroke" })) rect.setAttribute(name, value);
      const label = document.createElementNS(SVG, "text");
      label.setAttribute("x", box.x + box.w / 2);
      label.setAttribute("y", box.y - LABEL_GAP);
      label.setAttribute("text-anchor", "middle");
      label.setAttribute("fill", box.colour);
      label.textContent = box.label;
      group.append(rect, label);
    }
    sizeLabels();
    loadImage(pair.id);
  }

  // Labels keep the desktop's size on screen whatever the image is scaled to.
  function sizeLabels() {
    const view = $("view");
    const shown = view.getBoundingClientRect().width;
    const box = view.viewBox.baseVal;
    if (!shown || !box || !box.width) return;
    const scale = Math.max(box.width / shown, box.height / view.getBoundingClientRect().height);
    for (const label of $("boxes").querySelectorAll("text")) {
      label.setAttribute("font-size", LABEL_PX * scale);
    }
  }

  async function loadImage(id) {
    const wanted = () => id === shownPair;
    if (!await showImage(`/api/image/${encodeURIComponent(id)}`, $("picture"), wanted)) {
      if (wanted()) await refresh();   // no longer the current pair
    } else if (wanted()) {
      $("view").dataset.loaded = id;
    }
  }

  function setControls() {
    const open = state !== null && state.status === "open" && state.pair !== null;
    for (const id of ["b1", "b2", "bk", "bq"]) $(id).disabled = busy || !open;
    $("resume").hidden = state === null || state.status !== "stopped";
    $("resume").disabled = busy;
    document.body.dataset.busy = busy ? "1" : "";
  }

  async function send(method, path, body) {
    busy = true;
    setControls();
    try {
      await handle(await call(method, path, body));
    } finally {
      busy = false;
      setControls();
    }
  }

  function answer(value) {
    if (busy || state === null || state.status !== "open" || !state.pair) return;
    send("POST", "/api/answer", { pair: state.pair.id, answer: value });
  }

  const refresh = () => send("GET", "/api/state");

  document.addEventListener("keydown", (event) => {
    if (event.repeat || event.ctrlKey || event.altKey || event.metaKey) return;
    const value = KEYS[event.key];
    if (value !== undefined) { event.preventDefault(); answer(value); }
  });
  for (const button of document.querySelectorAll("button[data-answer]")) {
    button.addEventListener("click", () => answer(button.dataset.answer));
  }
  $("resume").addEventListener("click", () => send("POST", "/api/resume"));
  window.addEventListener("resize", sizeLabels);

  if (token) refresh(); else setControls();
})();
