"use strict";
// The web collector's page (affordance_ros/gui/web.py): draws the rater's current pair as
// the server describes it (its one or two pictures: image size, the red "1" and blue "2"
// boxes in image pixels) and posts answers. The rater's token is the URL fragment (#TOKEN): it is sent only as a Bearer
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

  // A pair is one picture with both boxes, or (across images) image i with the red "1"
  // beside image j with the blue "2", each captioned with its file name.
  function drawPair(pair) {
    if (pair.id === shownPair) return;
    shownPair = pair.id;
    $("view").dataset.pair = pair.id;
    const cross = pair.images.length > 1;
    for (const side of [0, 1]) {
      const picture = pair.images[side];
      $(`side${side}`).hidden = picture === undefined;
      if (picture === undefined) {   // nothing of the last pair's second picture stays
        $(`boxes${side}`).replaceChildren();
        $(`picture${side}`).removeAttribute("href");
        continue;
      }
      const view = $(`view${side}`);
      frame(view, $(`picture${side}`), picture.width, picture.height);
      view.setAttribute("aria-label", `${picture.image} with ` + picture.boxes.map(
        (box) => `patch ${box.label} in ${box.colour}`).join(" and "));
      const name = $(`name${side}`);
      name.hidden = !cross;
      name.textContent = cross ? `${picture.boxes.map((b) => b.label).join(" ")}: ` +
                                 picture.image : "";
      name.style.color = cross ? picture.boxes[0].colour : "";
      drawBoxes($(`boxes${side}`), picture.boxes);
    }
    sizeLabels();
    loadImages(pair);
  }

  function drawBoxes(group, boxes) {
    group.replaceChildren();
    for (const box of boxes) {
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
  }

  // Labels keep the desktop's size on screen whatever each image is scaled to.
  function sizeLabels() {
    for (const side of [0, 1]) {
      const view = $(`view${side}`);
      const shown = view.getBoundingClientRect();
      const box = view.viewBox.baseVal;
      if (!shown.width || !box || !box.width) continue;
      const scale = Math.max(box.width / shown.width, box.height / shown.height);
      for (const label of $(`boxes${side}`).querySelectorAll("text")) {
        label.setAttribute("font-size", LABEL_PX * scale);
      }
    }
  }

  // The pair's pictures, by pair id and index (the server knows which images they are).
  async function loadImages(pair) {
    const id = pair.id;
    const wanted = () => id === shownPair;
    const shown = await Promise.all(pair.images.map((_, side) => showImage(
      `/api/image/${encodeURIComponent(id)}/${side}`, $(`picture${side}`), wanted)));
    if (!shown.every(Boolean)) {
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
