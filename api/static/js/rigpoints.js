// The upload form's first frames (docs/rig-and-metadata.md, placing the rig): each chosen video's first frame,
// on which the user clicks the clamp centre and the tip at rest (base_points_px), for
// markerless tracking the tip where tracking starts (tracking.initial_tip_px), and drags a
// region of interest (roi_px). All of it is optional: cameras already in the base frame need
// no clicks.
//
// Coordinates are the video frame's pixels as OpenCV counts them: u the column, v the row,
// integers at pixel centres, so the frame spans [-0.5, width - 0.5]. A click's position in
// CSS pixels is scaled by the frame's size over the canvas's on-screen box (and by the zoom:
// the wheel magnifies up to MAX_ZOOM times about the pointer, for HD frames shown small); the
// canvas's own backing store is the on-screen box times the device pixel ratio (sharp marks
// on any screen) and never enters the conversion.
//
// The first frame: the browser's own decoder when it can (H.264, VP9, AV1: no upload), else
// POST /previews, which decodes it as the pipeline does (MPEG-4 Part 2, MJPEG, lab codecs).
// A browser frame whose size is not the camera's image_size (a rotated phone video, non-square
// pixels) is not trusted either: the server's frame is the pipeline's.

import { request } from "./api.js";
import { h, InputError } from "./dom.js";

const VIEWS = [
  ["side", "Side view"],
  ["iso", "Iso view"],
];
// what a click places, in the order the page asks for them
const POINTS = [
  ["clamp", "Clamp", "Click the centre of the clamp (the spiral's centre)."],
  ["tip", "Rest tip", "Click the tip of the strip at rest."],
  ["start", "Start tip", "Click the tip where tracking starts (markerless: in this frame)."],
];
const COLOURS = { clamp: "#00d0ff", tip: "#ff9f0a", start: "#ff2dd4", roi: "#ffe14d" };
const DRAG_CSS_PX = 5; // a press that moves farther is a box, not a click
const BROWSER_DECODE_MS = 5000; // past this the browser is taken not to decode the video
const MAX_ZOOM = 16;

/**
 * The first-frames fieldset for `form` (whose file inputs are named side and iso). Returns
 * `{ element, apply(metadata), reset() }`: `apply` adds the clicked points to the metadata
 * document (async: it waits for the cameras file to be read), or throws an InputError that
 * says what is missing.
 */
export function rigPoints(form) {
  const method = h(
    "select",
    { name: "tracking_method" },
    h("option", { value: "marker" }, "marker (a coloured dot on the tip)"),
    h("option", { value: "markerless" }, "markerless (click the start tip)"),
  );
  const known = { cameras: null, tracking: null, read: Promise.resolve() };
  const views = Object.fromEntries(VIEWS.map(([name, title]) => [name, makeView(name, title)]));
  const markerless = () => method.value === "markerless";
  const refresh = () => Object.values(views).forEach((view) => view.setMarkerless(markerless()));
  method.addEventListener("change", refresh);

  for (const [name] of VIEWS) {
    form.elements[name].addEventListener("change", () => {
      const file = form.elements[name].files[0];
      views[name].load(file, () => known.cameras?.[name]?.image_size);
    });
  }
  // the cameras file says each camera's image_size (a browser frame must have it) and may
  // say the tracking method
  form.elements.cameras_file.addEventListener("change", () => {
    const file = form.elements.cameras_file.files[0];
    known.read = (async () => {
      known.cameras = known.tracking = null;
      if (!file) return;
      try {
        const document = JSON.parse(await file.text());
        known.cameras = "cameras" in document ? document.cameras : document;
        known.tracking = document.tracking ?? null;
      } catch {
        return; // the upload says what is wrong with the file
      }
      if (known.tracking?.method === "markerless" || known.tracking?.method === "marker") {
        method.value = known.tracking.method;
        refresh();
      }
      // a frame the browser decoded at another size than the camera's is not the pipeline's
      for (const [name] of VIEWS) {
        const expected = known.cameras?.[name]?.image_size;
        if (views[name].source() === "browser" && !fits(views[name].frameSize(), expected))
          views[name].load(form.elements[name].files[0], () => expected);
      }
    })();
  });

  const element = h(
    "fieldset",
    { id: "rig-points" },
    h("legend", {}, "First frames: tracking and the rig's place (optional)"),
    h(
      "p",
      { class: "note" },
      "Click on each view's first frame: the clamp centre, then the tip at rest; helixlab " +
        "places the actuator's base frame from them (origin at the clamp, x towards the tip, " +
        "z up in the side view). Drag a box to limit tracking to where the actuator moves. " +
        "Scroll over a frame to zoom in for precision. Leave it all if the cameras are in " +
        "the actuator's base frame already.",
    ),
    h("label", { class: "inline" }, "Tracking", method),
    h(
      "div",
      { class: "rig-views" },
      Object.values(views).map((view) => view.element),
    ),
  );
  refresh();

  async function apply(metadata) {
    await known.read;
    const points = Object.fromEntries(VIEWS.map(([name]) => [name, views[name].points()]));
    const titled = (name) => VIEWS.find(([n]) => n === name)[1].toLowerCase();
    for (const [name] of VIEWS) {
      // points on a frame of another size than the camera's are in other pixels
      const size = views[name].frameSize();
      const expected = known.cameras?.[name]?.image_size;
      const clicked = Object.values(points[name]).some(Boolean);
      if (clicked && size && !fits(size, expected))
        throw new InputError(
          `first frames: the ${name} video's first frame is ${size.join(" × ")} px, but the ` +
            `${name} camera's image_size is ${expected.join(" × ")} px`,
        );
    }

    const placed = VIEWS.filter(([name]) => points[name].clamp || points[name].tip);
    if (placed.length) {
      for (const [name] of VIEWS)
        for (const [key, label] of [
          ["clamp", "clamp centre"],
          ["tip", "rest tip"],
        ])
          if (!points[name][key])
            throw new InputError(
              `first frames: the ${titled(name)} has no ${label} yet; click it, or Reset ` +
                "both views to leave the cameras as they are",
            );
      metadata.base_points_px = {
        side: { clamp: points.side.clamp, tip: points.side.tip },
        iso: { clamp: points.iso.clamp, tip: points.iso.tip },
        up: "side",
      };
    }

    const tracking = { ...(metadata.tracking ?? {}), method: method.value };
    if (markerless()) {
      const started = VIEWS.filter(([name]) => points[name].start);
      if (started.length === VIEWS.length)
        tracking.initial_tip_px = { side: points.side.start, iso: points.iso.start };
      else if (started.length || !tracking.initial_tip_px) {
        const missing = VIEWS.filter(([name]) => !points[name].start).map(([n]) => titled(n));
        throw new InputError(
          `first frames: markerless tracking needs the start tip in both views; click it in ` +
            `the ${missing.join(" and the ")}`,
        );
      }
    }
    metadata.tracking = tracking;

    const roi = {};
    for (const [name] of VIEWS) if (points[name].roi) roi[name] = points[name].roi;
    if (Object.keys(roi).length) metadata.roi_px = roi;
    return metadata;
  }

  function reset() {
    Object.values(views).forEach((view) => view.load(null));
  }

  return { element, apply, reset };
}

/** One view: its canvas, the point the next click places, undo and reset. */
function makeView(name, title) {
  const canvas = h("canvas", { "aria-label": `${title}: first frame` });
  const stage = h("div", { class: "rig-frame" }, canvas);
  const say = h("p", { class: "rig-say", "aria-live": "polite" });
  const source = h("span", { class: "note rig-source" });
  const choices = {};
  const chooser = h(
    "div",
    { class: "rig-choose", role: "radiogroup", "aria-label": `${title}: the next click places` },
    POINTS.map(([key, label]) => {
      choices[key] = h("input", { type: "radio", name: `rig-${name}`, value: key });
      choices[key].addEventListener("change", () => choose(key));
      return h("label", { class: "inline", dataset: { point: key } }, choices[key], label);
    }),
  );
  const readout = h("ul", { class: "rig-readout" });
  const undoButton = h("button", { type: "button", class: "undo" }, "Undo");
  const resetButton = h("button", { type: "button", class: "reset" }, "Reset");
  const sameButton = h("button", { type: "button", class: "same" }, "Start tip = rest tip");
  const element = h(
    "div",
    { class: "rig-view", dataset: { view: name, state: "empty" } },
    h("div", { class: "rig-head" }, h("strong", {}, title), source),
    chooser,
    say,
    stage,
    readout,
    h("div", { class: "rig-buttons" }, undoButton, resetButton, sameButton),
  );

  let frame = null; // { image, width, height, source }
  let loading = 0; // which load is the latest: an older one's frame is dropped
  let enabled = ["clamp", "tip"];
  let step = "clamp";
  let marks = { clamp: null, tip: null, start: null, roi: null };
  let history = []; // [kind, value before] per action, for undo
  let press = null; // { x, y (CSS px), at: [u, v] } while the button is down
  let box = null; // the box being dragged, frame px
  // what the canvas shows: the frame from `origin` (frame px from its top-left corner, edges,
  // not centres), magnified `zoom` times; 1 and [0, 0] show it whole
  let zoom = 1;
  let origin = [0, 0];

  function load(file, expectedSize = () => null) {
    const mine = ++loading;
    frame?.image.close?.();
    frame = null;
    setView(1, [0, 0]);
    marks = { clamp: null, tip: null, start: null, roi: null };
    history = [];
    step = enabled[0];
    source.textContent = "";
    element.dataset.state = file ? "loading" : "empty";
    delete element.dataset.source;
    update();
    if (!file) return;
    firstFrame(file, expectedSize).then(
      (decoded) => {
        if (mine !== loading) return;
        frame = decoded;
        element.dataset.state = "ready";
        element.dataset.source = decoded.source;
        canvas.dataset.width = decoded.width;
        canvas.dataset.height = decoded.height;
        canvas.style.aspectRatio = `${decoded.width} / ${decoded.height}`;
        source.textContent =
          `${decoded.width} × ${decoded.height} px, decoded by ` +
          (decoded.source === "browser" ? "this browser" : "the server");
        update();
      },
      (error) => {
        if (mine !== loading) return;
        element.dataset.state = "error";
        say.textContent = `Cannot show the first frame: ${error.message}`;
        say.classList.add("error");
      },
    );
  }

  function setMarkerless(on) {
    enabled = on ? ["clamp", "tip", "start"] : ["clamp", "tip"];
    if (step === "done" || !enabled.includes(step)) step = next();
    update();
  }

  /** The first enabled point not placed yet, or "done". */
  const next = () => enabled.find((key) => !marks[key]) ?? "done";

  function choose(key) {
    step = key;
    update();
  }

  function place(kind, value) {
    history.push([kind, marks[kind]]);
    marks[kind] = value;
    if (kind !== "roi") step = next();
    update();
  }

  function undo() {
    const last = history.pop();
    if (!last) return;
    const [kind, before] = last;
    marks[kind] = before;
    if (kind !== "roi") step = kind;
    update();
  }

  undoButton.addEventListener("click", undo);
  resetButton.addEventListener("click", () => {
    marks = { clamp: null, tip: null, start: null, roi: null };
    history = [];
    step = enabled[0];
    update();
  });
  sameButton.addEventListener("click", () => place("start", marks.tip));

  // -- pointer: a click places the chosen point, a drag a box -------------------------------
  canvas.addEventListener("pointerdown", (event) => {
    if (!frame || event.button !== 0) return;
    event.preventDefault();
    canvas.setPointerCapture(event.pointerId);
    press = { x: event.clientX, y: event.clientY, at: toFrame(event) };
  });
  canvas.addEventListener("pointermove", (event) => {
    if (!press) return;
    if (Math.hypot(event.clientX - press.x, event.clientY - press.y) > DRAG_CSS_PX) {
      box = ordered(press.at, toFrame(event));
      draw();
    }
  });
  canvas.addEventListener("pointerup", (event) => {
    if (!press) return;
    const dragged = Math.hypot(event.clientX - press.x, event.clientY - press.y) > DRAG_CSS_PX;
    const at = press.at;
    press = box = null;
    if (dragged) {
      const roi = ordered(at, toFrame(event));
      if (roi[0] < roi[2] && roi[1] < roi[3]) place("roi", roi);
      else draw();
    } else if (step !== "done") place(step, at);
  });
  canvas.addEventListener("pointercancel", () => {
    press = box = null;
    draw();
  });

  /** The event's position in frame pixels (u, v), inside the frame, to 0.1 px. */
  function toFrame(event) {
    const [x, y] = edges(event);
    // pixel centres at integers: the pixel u covers [u - 0.5, u + 0.5)
    return [clampTo(x - 0.5, frame.width - 1), clampTo(y - 0.5, frame.height - 1)];
  }

  /** The event's position in frame px from the frame's top-left corner (pixel edges). */
  function edges(event) {
    const rect = canvas.getBoundingClientRect(); // the canvas has no border or padding
    return [
      origin[0] + ((event.clientX - rect.left) / rect.width) * (frame.width / zoom),
      origin[1] + ((event.clientY - rect.top) / rect.height) * (frame.height / zoom),
    ];
  }

  function setView(magnification, corner) {
    zoom = magnification;
    origin = corner;
    // for the tests and anyone scripting the page: how a click maps to frame pixels
    Object.assign(canvas.dataset, { zoom, originU: origin[0], originV: origin[1] });
  }

  // the wheel zooms about the pointer: the frame pixel under it stays under it
  canvas.addEventListener(
    "wheel",
    (event) => {
      if (!frame) return;
      event.preventDefault();
      const rect = canvas.getBoundingClientRect();
      const at = edges(event);
      const next = Math.min(MAX_ZOOM, Math.max(1, zoom * Math.exp(-event.deltaY * 0.002)));
      const fraction = [
        (event.clientX - rect.left) / rect.width,
        (event.clientY - rect.top) / rect.height,
      ];
      const size = [frame.width / next, frame.height / next];
      const full = [frame.width, frame.height];
      setView(
        next,
        [0, 1].map((i) => Math.min(full[i] - size[i], Math.max(0, at[i] - fraction[i] * size[i]))),
      );
      draw();
    },
    { passive: false },
  );

  // -- what is on screen ----------------------------------------------------------------------
  function update() {
    element.dataset.step = step;
    for (const [key] of POINTS) {
      choices[key].checked = key === step;
      choices[key].disabled = !frame;
      choices[key].closest("label").hidden = !enabled.includes(key);
    }
    undoButton.disabled = !history.length;
    resetButton.disabled = !history.length && !Object.values(marks).some(Boolean);
    sameButton.hidden = !enabled.includes("start");
    sameButton.disabled = !frame || !marks.tip;
    if (element.dataset.state !== "error") {
      say.classList.remove("error");
      say.textContent = instruction();
    }
    const rows = POINTS.filter(([key]) => enabled.includes(key) && marks[key]).map(
      ([key, label]) =>
        h("li", { dataset: { point: key } }, swatch(key), `${label}: `, pixel(marks[key])),
    );
    if (marks.roi)
      rows.push(
        h(
          "li",
          { dataset: { point: "roi" } },
          swatch("roi"),
          `Region: ${pixel(marks.roi.slice(0, 2))} to ${pixel(marks.roi.slice(2))}`,
        ),
      );
    readout.replaceChildren(...rows);
    draw();
  }

  function instruction() {
    const state = element.dataset.state;
    if (state === "empty") return `Choose the ${name} video above to see its first frame.`;
    if (state === "loading") return "Decoding the first frame…";
    if (step === "done")
      return marks.roi
        ? "All points placed, and the region. Choose a point above to place it again."
        : "All points placed. Drag a box around where the actuator moves to limit tracking " +
            "to it (optional); choose a point above to place it again.";
    const text = POINTS.find(([key]) => key === step)[2];
    return `${text} Or drag a box around where the actuator moves.`;
  }

  function draw() {
    const rect = canvas.getBoundingClientRect();
    const ratio = window.devicePixelRatio || 1;
    const width = Math.max(1, Math.round(rect.width * ratio));
    const height = Math.max(1, Math.round(rect.height * ratio));
    if (canvas.width !== width || canvas.height !== height) {
      canvas.width = width;
      canvas.height = height;
    }
    const context = canvas.getContext("2d");
    context.setTransform(1, 0, 0, 1, 0, 0);
    context.clearRect(0, 0, width, height);
    if (!frame) return;
    // magnified, the frame's own pixels show: what is clicked is what was recorded
    context.imageSmoothingEnabled = zoom < 4;
    const shown = [frame.width / zoom, frame.height / zoom];
    context.drawImage(frame.image, ...origin, ...shown, 0, 0, width, height);
    const scale = width / shown[0]; // backing-store px per frame px
    // a pixel's centre, u + 0.5 from the frame's edge
    const at = ([u, v]) => [(u + 0.5 - origin[0]) * scale, (v + 0.5 - origin[1]) * scale];
    const unit = ratio; // one CSS px
    for (const [key, label] of POINTS) {
      if (!enabled.includes(key) || !marks[key]) continue;
      const [x, y] = at(marks[key]);
      // the start tip is often the rest tip itself: its label goes below, not over the other
      mark(context, x, y, COLOURS[key], label, unit, key === "start" ? 20 : -8);
    }
    for (const [roi, dashed] of [
      [marks.roi, false],
      [box, true],
    ]) {
      if (!roi) continue;
      const [x0, y0] = at(roi.slice(0, 2));
      const [x1, y1] = at(roi.slice(2));
      context.save();
      context.strokeStyle = COLOURS.roi;
      context.lineWidth = 2 * unit;
      context.setLineDash(dashed ? [6 * unit, 4 * unit] : []);
      context.strokeRect(x0, y0, x1 - x0, y1 - y0);
      context.restore();
    }
  }

  new ResizeObserver(() => draw()).observe(canvas);

  return {
    element,
    load,
    setMarkerless,
    frameSize: () => (frame ? [frame.width, frame.height] : null),
    source: () => frame?.source ?? null,
    points: () => ({
      clamp: marks.clamp,
      tip: marks.tip,
      start: enabled.includes("start") ? marks.start : null,
      roi: marks.roi,
    }),
  };
}

/**
 * A cross in a ring at (x, y) (backing-store px) with its label `below` CSS px lower;
 * `unit` is one CSS px.
 */
function mark(context, x, y, colour, label, unit, below) {
  context.save();
  context.lineWidth = 3 * unit;
  context.strokeStyle = "rgba(0, 0, 0, 0.65)"; // a dark halo: visible on a light bench too
  outline(context, x, y, unit);
  context.lineWidth = 1.5 * unit;
  context.strokeStyle = colour;
  outline(context, x, y, unit);
  context.font = `${12 * unit}px system-ui, sans-serif`;
  context.lineWidth = 3 * unit;
  context.strokeStyle = "rgba(0, 0, 0, 0.75)";
  context.fillStyle = colour;
  context.strokeText(label, x + 10 * unit, y + below * unit);
  context.fillText(label, x + 10 * unit, y + below * unit);
  context.restore();
}

function outline(context, x, y, unit) {
  context.beginPath();
  context.arc(x, y, 7 * unit, 0, 2 * Math.PI);
  for (const [dx, dy] of [
    [1, 0],
    [-1, 0],
    [0, 1],
    [0, -1],
  ]) {
    // arms from the ring inwards, leaving the clicked pixel itself uncovered
    context.moveTo(x + dx * 11 * unit, y + dy * 11 * unit);
    context.lineTo(x + dx * 2.5 * unit, y + dy * 2.5 * unit);
  }
  context.stroke();
}

const swatch = (key) => h("span", { class: "swatch", style: `background: ${COLOURS[key]}` });
const pixel = ([u, v]) => `(${u.toFixed(1)}, ${v.toFixed(1)}) px`;
const clampTo = (x, high) => Math.round(Math.min(Math.max(x, 0), high) * 10) / 10;

/** Whether a frame of `size` [w, h] px fits a camera's `imageSize` (true when unknown). */
const fits = (size, imageSize) =>
  !Array.isArray(imageSize) || (size[0] === imageSize[0] && size[1] === imageSize[1]);

/** [u0, v0, u1, v1] of the box with corners `a` and `b`. */
function ordered(a, b) {
  return [Math.min(a[0], b[0]), Math.min(a[1], b[1]), Math.max(a[0], b[0]), Math.max(a[1], b[1])];
}

// -- the first frame ----------------------------------------------------------------------------

/**
 * The first frame of `file`: `{ image (drawable), width, height, source }`, source "browser"
 * or "server". `expectedSize()` is the camera's [width, height] when known.
 */
async function firstFrame(file, expectedSize) {
  try {
    const decoded = await browserFrame(file);
    if (fits([decoded.width, decoded.height], expectedSize())) return decoded;
  } catch {
    // not a codec this browser decodes: the server's reader does
  }
  const data = new FormData();
  data.append("video", file);
  const response = await request("/previews", { method: "POST", body: data });
  const image = await createImageBitmap(await response.blob());
  return { image, width: image.width, height: image.height, source: "server" };
}

/** The first frame as this browser decodes it, or a rejection when it cannot. */
function browserFrame(file) {
  return new Promise((resolve, reject) => {
    const url = URL.createObjectURL(file);
    const video = document.createElement("video");
    video.muted = true;
    video.preload = "auto";
    let settled = false;
    const finish = (settle, value) => {
      if (settled) return;
      settled = true;
      clearTimeout(timer);
      video.removeAttribute("src");
      video.load(); // lets the decoder go
      URL.revokeObjectURL(url);
      settle(value);
    };
    const timer = setTimeout(
      () => finish(reject, new Error("the browser did not decode it in time")),
      BROWSER_DECODE_MS,
    );
    video.addEventListener(
      "loadeddata",
      async () => {
        if (!video.videoWidth || !video.videoHeight) {
          finish(reject, new Error("no video track this browser decodes"));
          return;
        }
        try {
          const image = await createImageBitmap(video); // the frame at t = 0, shown now
          finish(resolve, {
            image,
            width: video.videoWidth,
            height: video.videoHeight,
            source: "browser",
          });
        } catch (error) {
          finish(reject, error);
        }
      },
      { once: true },
    );
    video.addEventListener("error", () => finish(reject, new Error("not decodable here")), {
      once: true,
    });
    video.src = url;
  });
}
