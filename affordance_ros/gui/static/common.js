"use strict";
// What the collector's and the painter's pages share (affordance_ros/gui/web.py): the
// rater's token, read from the URL fragment (#TOKEN) and sent only as a Bearer header, API
// calls that retry until the server replies, the status line, and authorised images.
const affordance = (() => {
  const token = decodeURIComponent(location.hash.slice(1));
  const sleep = (ms) => new Promise((done) => setTimeout(done, ms));
  const $ = (id) => document.getElementById(id);

  function message(text, error = false) {
    $("message").textContent = text;
    $("message").className = error ? "error" : "";
  }

  // One API call; network errors and 5xx replies are retried with the same request until a
  // reply comes (answers are idempotent by pair id, saves replace the image's rows).
  async function call(method, path, body) {
    const headers = { "Authorization": `Bearer ${token}` };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    for (let wait = 500; ; wait = Math.min(2 * wait, 8000)) {
      let response = null;
      try {
        response = await fetch(path, { method, headers, cache: "no-store",
          body: body === undefined ? undefined : JSON.stringify(body) });
      } catch (error) {
        response = null;
      }
      if (response !== null && response.status < 500) return response;
      message(`the server did not answer (${response ? response.status : "no connection"}); ` +
              "retrying...", true);
      await sleep(wait);
    }
  }

  // The JSON body of a reply; a 401 / 403 says so on the page.
  async function reply(response) {
    let body = {};
    try { body = await response.json(); } catch (error) { body = {}; }
    if (response.status === 401 || response.status === 403) {
      message(`${body.error || "not allowed"}: open the URL the server printed for you`, true);
    }
    return body;
  }

  const imageUrls = new Map();   // <image> element -> the object URL it shows
  // Fetch an image with the token and show it in the SVG <image> ``picture``; false if the
  // server refused it.
  async function showImage(path, picture, stillWanted) {
    const response = await call("GET", path);
    if (!response.ok || !stillWanted()) return response.ok;
    const url = URL.createObjectURL(await response.blob());
    if (!stillWanted()) { URL.revokeObjectURL(url); return true; }
    if (imageUrls.has(picture)) URL.revokeObjectURL(imageUrls.get(picture));
    imageUrls.set(picture, url);
    picture.setAttribute("href", url);
    return true;
  }

  // Size the SVG for an image of width x height and clear its old picture.
  function frame(view, picture, width, height) {
    view.setAttribute("viewBox", `0 0 ${width} ${height}`);
    picture.setAttribute("width", width);
    picture.setAttribute("height", height);
    picture.removeAttribute("href");
  }

  if (!token) message("no rater token in this URL: open the URL the server printed for you",
                      true);
  return { token, sleep, $, message, call, reply, showImage, frame };
})();
