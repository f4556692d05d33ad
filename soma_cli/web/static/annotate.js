// The page of `soma annotate --serve`: the texture atlas with the detected markers outlined, and manual
// annotation of the missing ones, corner by corner (they may lie on different UV islands).
//
// Coordinates: atlas pixels as in OpenCV and the annotation JSON (x column, y row, (0, 0) the centre of the
// top-left texel), so texel i covers [i - 0.5, i + 0.5]. The view maps them to canvas CSS pixels:
// canvas = offset + scale * (atlas + 0.5). window.annotator exposes the mapping for scripted tests.
"use strict";

(function () {
  const CORNER_NAMES = ["top-left", "top-right", "bottom-right", "bottom-left"];
  const COLOURS = { detected: "#00d84a", replaced: "#9a9a9a", unassigned: "#ff9800", manual: "#e0007a",
                    selected: "#2f7dff" };
  const ZOOM_STEP = 1.25;
  const DRAG_THRESHOLD_PX = 4;

  const canvas = document.getElementById("atlas-canvas");
  const context = canvas.getContext("2d");
  const viewer = document.getElementById("viewer");
  const statusLine = document.getElementById("status");
  const errorsBox = document.getElementById("errors");
  const messageBox = document.getElementById("message");

  const model = {
    server: null,          // the last /api/state (or save answer)
    image: null,           // the atlas as an HTMLImageElement
    view: { scale: 1, x: 0, y: 0 },
    fitted: false,
    annotations: [],       // {id, instance, corners: [[x, y] | null] * 4}; id null until picked
    selected: null,        // one of annotations, or null
    history: [],           // {annotation, before, after}: corner lists before and after a change
    future: [],            // undone changes, for redo
    showDetected: true,
    cursor: null,          // atlas coordinates under the mouse
    finished: false,
    drawn: { detected: [], unassigned: [], manual: [] },
  };

  // ------------------------------------------------------------------------------------ geometry

  function atlasToCanvas(x, y) {
    return [model.view.x + model.view.scale * (x + 0.5), model.view.y + model.view.scale * (y + 0.5)];
  }

  function canvasToAtlas(cx, cy) {
    return [(cx - model.view.x) / model.view.scale - 0.5, (cy - model.view.y) / model.view.scale - 0.5];
  }

  function atlasToScreen(x, y) {
    const rect = canvas.getBoundingClientRect();
    const [cx, cy] = atlasToCanvas(x, y);
    return { x: rect.left + cx, y: rect.top + cy };
  }

  function screenToAtlas(sx, sy) {
    const rect = canvas.getBoundingClientRect();
    const [x, y] = canvasToAtlas(sx - rect.left, sy - rect.top);
    return { x: x, y: y };
  }

  function insideAtlas(x, y) {
    const atlas = model.server.atlas;
    return x >= -0.5 && x <= atlas.width - 0.5 && y >= -0.5 && y <= atlas.height - 0.5;
  }

  function keyOf(id, instance) { return id + "/" + instance; }

  function labelOf(annotation) {
    return annotation.id === null ? "(no id yet)" : keyOf(annotation.id, annotation.instance);
  }

  // ---------------------------------------------------------------------------------------- view

  function resizeCanvas() {
    const ratio = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(canvas.clientWidth * ratio));
    canvas.height = Math.max(1, Math.round(canvas.clientHeight * ratio));
    if (!model.fitted && model.server && canvas.clientWidth > 0) {
      fit();
    }
    draw();
  }

  function fitScale() {
    const atlas = model.server.atlas;
    return 0.96 * Math.min(canvas.clientWidth / atlas.width, canvas.clientHeight / atlas.height);
  }

  function fit() {
    const atlas = model.server.atlas;
    const scale = fitScale();
    model.view = { scale: scale, x: (canvas.clientWidth - scale * atlas.width) / 2,
                   y: (canvas.clientHeight - scale * atlas.height) / 2 };
    model.fitted = true;
    draw();
  }

  function zoomAt(factor, cx, cy) {
    const old = model.view.scale;
    const scale = Math.min(64, Math.max(fitScale() / 8, old * factor));
    model.view.x = cx - (cx - model.view.x) * scale / old;
    model.view.y = cy - (cy - model.view.y) * scale / old;
    model.view.scale = scale;
    draw();
  }

  function zoomCentre(factor) { zoomAt(factor, canvas.clientWidth / 2, canvas.clientHeight / 2); }

  function centreOn(x, y) {
    const [cx, cy] = atlasToCanvas(x, y);
    model.view.x += canvas.clientWidth / 2 - cx;
    model.view.y += canvas.clientHeight / 2 - cy;
    draw();
  }

  // ---------------------------------------------------------------------------------------- draw

  function polygon(corners, colour, dashed, width) {
    context.save();
    context.strokeStyle = colour;
    context.lineWidth = width;
    context.setLineDash(dashed ? [6, 4] : []);
    for (let i = 0; i < 4; i++) {
      const a = corners[i], b = corners[(i + 1) % 4];
      if (a === null || b === null) continue;
      const [ax, ay] = atlasToCanvas(a[0], a[1]);
      const [bx, by] = atlasToCanvas(b[0], b[1]);
      context.beginPath();
      context.moveTo(ax, ay);
      context.lineTo(bx, by);
      context.stroke();
    }
    context.restore();
  }

  function label(text, x, y, colour) {
    const [cx, cy] = atlasToCanvas(x, y);
    context.save();
    context.font = "bold 12px ui-monospace, monospace";
    context.textAlign = "center";
    context.textBaseline = "middle";
    context.lineWidth = 3;
    context.strokeStyle = "rgba(0, 0, 0, 0.8)";
    context.strokeText(text, cx, cy);
    context.fillStyle = colour;
    context.fillText(text, cx, cy);
    context.restore();
  }

  function centre(corners) {
    const given = corners.filter((c) => c !== null);
    return [given.reduce((s, c) => s + c[0], 0) / given.length, given.reduce((s, c) => s + c[1], 0) / given.length];
  }

  function draw() {
    const ratio = window.devicePixelRatio || 1;
    context.setTransform(1, 0, 0, 1, 0, 0);
    context.clearRect(0, 0, canvas.width, canvas.height);
    context.setTransform(ratio, 0, 0, ratio, 0, 0);
    model.drawn = { detected: [], unassigned: [], manual: [] };
    if (!model.server || !model.image) return;
    const atlas = model.server.atlas;
    context.imageSmoothingEnabled = model.view.scale < 2;  // zoomed in: show the texels
    context.drawImage(model.image, model.view.x, model.view.y, model.view.scale * atlas.width,
                      model.view.scale * atlas.height);
    const annotated = new Set(model.annotations.filter((a) => a.id !== null).map((a) => keyOf(a.id, a.instance)));
    if (model.showDetected) {
      for (const marker of model.server.detected) {
        const key = keyOf(marker.id, marker.instance);
        const replaced = annotated.has(key);
        polygon(marker.corners, replaced ? COLOURS.replaced : COLOURS.detected, replaced, 2);
        const [x, y] = centre(marker.corners);
        label(key, x, y, replaced ? COLOURS.replaced : COLOURS.detected);
        model.drawn.detected.push(key);
      }
      for (const read of model.server.unassigned) {
        polygon(read.corners, COLOURS.unassigned, true, 2);
        const [x, y] = centre(read.corners);
        label(read.id + "/?", x, y, COLOURS.unassigned);
        model.drawn.unassigned.push(read.id);
      }
    }
    for (const annotation of model.annotations) {
      const colour = annotation === model.selected ? COLOURS.selected : COLOURS.manual;
      polygon(annotation.corners, colour, true, 1.5);
      annotation.corners.forEach((corner, index) => {
        if (corner === null) return;
        const [cx, cy] = atlasToCanvas(corner[0], corner[1]);
        context.save();
        context.strokeStyle = colour;
        context.lineWidth = 2;
        context.beginPath();
        context.arc(cx, cy, 5, 0, 2 * Math.PI);
        context.moveTo(cx - 8, cy);
        context.lineTo(cx + 8, cy);
        context.moveTo(cx, cy - 8);
        context.lineTo(cx, cy + 8);
        context.stroke();
        context.restore();
        label(labelOf(annotation) + " " + index, corner[0] + 10 / model.view.scale, corner[1] - 10 / model.view.scale,
              colour);
      });
      model.drawn.manual.push(labelOf(annotation));
    }
    updateStatus();
  }

  function updateStatus() {
    let text = "zoom " + model.view.scale.toFixed(2);
    if (model.cursor) text += "  x " + model.cursor[0].toFixed(1) + "  y " + model.cursor[1].toFixed(1);
    const annotation = model.selected;
    if (annotation) {
      const next = annotation.corners.indexOf(null);
      text += "  |  " + labelOf(annotation) + ": " +
        (next < 0 ? "4 corners; Save, or pick another marker" : "click corner " + next + " (" + CORNER_NAMES[next] + ")");
    } else if (model.server) {
      text += "  |  pick a missing marker, or click its first corner";
    }
    statusLine.textContent = text;
  }

  // ------------------------------------------------------------------------------------- editing

  function copyCorners(corners) { return corners.map((c) => (c === null ? null : [c[0], c[1]])); }

  function change(annotation, after) {
    model.history.push({ annotation: annotation, before: copyCorners(annotation.corners), after: copyCorners(after) });
    model.future = [];
    annotation.corners = copyCorners(after);
  }

  function placeCorner(x, y) {
    if (model.finished) return;
    if (!insideAtlas(x, y)) {
      showMessage("", "that point is outside the atlas");
      return;
    }
    let annotation = model.selected;
    if (annotation === null) {
      annotation = { id: null, instance: null, corners: [null, null, null, null] };
      model.annotations.push(annotation);
      model.selected = annotation;
    }
    const slot = annotation.corners.indexOf(null);
    if (slot < 0) {
      showMessage("", labelOf(annotation) + " has its 4 corners: undo, delete it, or pick another marker");
      return;
    }
    const after = copyCorners(annotation.corners);
    after[slot] = [x, y];
    change(annotation, after);
    render();
  }

  function undo() {
    const step = model.history.pop();
    if (!step) return;
    step.annotation.corners = copyCorners(step.before);
    model.future.push(step);
    model.selected = step.annotation;
    render();
  }

  function redo() {
    const step = model.future.pop();
    if (!step) return;
    step.annotation.corners = copyCorners(step.after);
    model.history.push(step);
    model.selected = step.annotation;
    render();
  }

  function removeAnnotation(annotation) {
    model.annotations = model.annotations.filter((a) => a !== annotation);
    model.history = model.history.filter((s) => s.annotation !== annotation);
    model.future = model.future.filter((s) => s.annotation !== annotation);
    if (model.selected === annotation) model.selected = null;
    render();
  }

  function pickMarker(id, instance) {
    if (model.finished) return;
    const existing = model.annotations.find((a) => a.id === id && a.instance === instance);
    if (existing) {
      model.selected = existing;
    } else if (model.selected && model.selected.id === null) {
      model.selected.id = id;          // corners clicked first, id picked afterwards
      model.selected.instance = instance;
    } else {
      model.selected = { id: id, instance: instance, corners: [null, null, null, null] };
      model.annotations.push(model.selected);
    }
    render();
  }

  function useRead(read) {
    const annotation = model.selected;
    if (!annotation || annotation.id !== read.id) {
      showMessage("", "pick the missing marker " + read.id + "/instance this read is first");
      return;
    }
    change(annotation, read.corners);
    render();
  }

  function missingKeys() {
    const taken = new Set(model.server.detected.map((m) => keyOf(m.id, m.instance)));
    for (const a of model.annotations) if (a.id !== null) taken.add(keyOf(a.id, a.instance));
    return model.server.suit.filter((m) => !taken.has(keyOf(m.id, m.instance)));
  }

  // ------------------------------------------------------------------------------------- panel

  function button(text, className, onClick, title) {
    const b = document.createElement("button");
    b.textContent = text;
    if (className) b.className = className;
    if (title) b.title = title;
    b.addEventListener("click", onClick);
    return b;
  }

  function render() {
    const server = model.server;
    const missing = missingKeys();
    document.getElementById("summary").textContent =
      server.suit.length + " suit markers: " + server.detected.length + " detected, " +
      model.annotations.length + " annotated by hand, " + missing.length + " missing. Output: " + server.output;

    const missingList = document.getElementById("missing-list");
    missingList.replaceChildren();
    for (const m of missing) {
      const item = document.createElement("li");
      const b = button(keyOf(m.id, m.instance), "key", () => pickMarker(m.id, m.instance),
                       "annotate marker " + keyOf(m.id, m.instance));
      b.dataset.id = m.id;
      b.dataset.instance = m.instance;
      item.appendChild(b);
      missingList.appendChild(item);
    }
    if (missing.length === 0) {
      const item = document.createElement("li");
      item.textContent = "none";
      missingList.appendChild(item);
    }

    const manualList = document.getElementById("manual-list");
    manualList.replaceChildren();
    for (const annotation of model.annotations) {
      const item = document.createElement("li");
      const n = annotation.corners.filter((c) => c !== null).length;
      item.className = (annotation === model.selected ? "selected " : "") + (n === 4 ? "complete" : "");
      item.dataset.key = labelOf(annotation);
      item.dataset.corners = String(n);
      const name = document.createElement("span");
      name.className = "label";
      name.textContent = labelOf(annotation);
      name.addEventListener("click", () => {
        model.selected = annotation;
        const given = annotation.corners.filter((c) => c !== null);
        if (given.length) centreOn(given[given.length - 1][0], given[given.length - 1][1]);
        render();
      });
      const count = document.createElement("span");
      count.className = "count";
      count.textContent = n + "/4";
      item.append(name, count, button("Delete", "delete", () => removeAnnotation(annotation),
                                      "delete the annotation of " + labelOf(annotation)));
      manualList.appendChild(item);
    }

    const reads = server.unassigned;
    document.getElementById("unassigned-section").hidden = reads.length === 0;
    const readList = document.getElementById("unassigned-list");
    readList.replaceChildren();
    reads.forEach((read) => {
      const item = document.createElement("li");
      const [x, y] = centre(read.corners);
      const name = document.createElement("span");
      name.className = "label";
      name.textContent = read.id + " at (" + x.toFixed(0) + ", " + y.toFixed(0) + ")";
      name.addEventListener("click", () => centreOn(x, y));
      item.append(name, button("Use", "use", () => useRead(read), "give these 4 corners to the picked marker"));
      readList.appendChild(item);
    });

    document.getElementById("undo").disabled = model.finished || model.history.length === 0;
    document.getElementById("redo").disabled = model.finished || model.future.length === 0;
    for (const b of document.querySelectorAll("#missing-list button, #manual-list button, #unassigned-list button, #save, #finish")) {
      if (model.finished) b.disabled = true;
    }
    draw();
  }

  function showMessage(message, error) {
    messageBox.textContent = message || "";
    errorsBox.textContent = error || "";
  }

  // ---------------------------------------------------------------------------------------- server

  async function save(finish) {
    if (model.finished) return;
    const unnamed = model.annotations.filter((a) => a.id === null);
    if (unnamed.length) {
      showMessage("", "an annotation has no id yet: pick its marker in the missing list (or delete it)");
      return;
    }
    const body = { manual: model.annotations.map((a) => ({ id: a.id, instance: a.instance, corners: a.corners })) };
    showMessage("saving...", "");
    let answer;
    try {
      const response = await fetch(finish ? "/api/finish" : "/api/save", {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
      });
      answer = await response.json();
    } catch (error) {
      showMessage("", "cannot reach the server: " + error);
      return;
    }
    if (!answer.ok) {
      showMessage("", answer.errors.join("\n"));
      return;
    }
    model.server = answer.state;
    const c = answer.state.counts;
    showMessage("Saved " + c.markers + " markers (" + c.detected + " detected, " + c.manual + " manual), " +
                c.missing + " missing, to " + answer.state.output + (answer.stopping ? ". The server has stopped." : "."), "");
    if (answer.stopping) {
      model.finished = true;
      document.body.classList.add("finished");
    }
    render();
  }

  async function load() {
    const response = await fetch("/api/state");
    model.server = await response.json();
    model.annotations = model.server.manual.map((m) => ({ id: m.id, instance: m.instance, corners: copyCorners(m.corners) }));
    const image = new Image();
    await new Promise((resolve, reject) => {
      image.onload = resolve;
      image.onerror = () => reject(new Error("cannot load the atlas image"));
      image.src = model.server.atlas.url;
    });
    model.image = image;
    resizeCanvas();
    fit();
    render();
    window.annotator.ready = true;
  }

  // ---------------------------------------------------------------------------------------- input

  let press = null;  // {x, y, viewX, viewY, panning, pointerId} while a button is down on the canvas

  canvas.addEventListener("pointerdown", (event) => {
    if (event.button !== 0 && event.button !== 1) return;
    canvas.setPointerCapture(event.pointerId);
    press = { x: event.clientX, y: event.clientY, viewX: model.view.x, viewY: model.view.y,
              panning: event.button === 1, pointerId: event.pointerId };
  });

  canvas.addEventListener("pointermove", (event) => {
    const p = screenToAtlas(event.clientX, event.clientY);
    model.cursor = [p.x, p.y];
    if (press) {
      const dx = event.clientX - press.x, dy = event.clientY - press.y;
      if (!press.panning && Math.hypot(dx, dy) > DRAG_THRESHOLD_PX) press.panning = true;
      if (press.panning) {
        canvas.classList.add("panning");
        model.view.x = press.viewX + dx;
        model.view.y = press.viewY + dy;
      }
    }
    draw();
  });

  canvas.addEventListener("pointerup", (event) => {
    if (!press) return;
    const wasPanning = press.panning;
    press = null;
    canvas.classList.remove("panning");
    if (!wasPanning && event.button === 0) {
      const p = screenToAtlas(event.clientX, event.clientY);
      placeCorner(p.x, p.y);
    }
  });

  canvas.addEventListener("pointercancel", () => { press = null; canvas.classList.remove("panning"); });

  canvas.addEventListener("wheel", (event) => {
    event.preventDefault();
    const rect = canvas.getBoundingClientRect();
    const delta = event.deltaMode === 1 ? event.deltaY * 16 : event.deltaY;
    zoomAt(Math.exp(-delta / 500), event.clientX - rect.left, event.clientY - rect.top);
  }, { passive: false });

  document.getElementById("zoom-in").addEventListener("click", () => zoomCentre(ZOOM_STEP));
  document.getElementById("zoom-out").addEventListener("click", () => zoomCentre(1 / ZOOM_STEP));
  document.getElementById("zoom-fit").addEventListener("click", () => fit());
  document.getElementById("show-detected").addEventListener("change", (event) => {
    model.showDetected = event.target.checked;
    draw();
  });
  document.getElementById("undo").addEventListener("click", undo);
  document.getElementById("redo").addEventListener("click", redo);
  document.getElementById("save").addEventListener("click", () => save(false));
  document.getElementById("finish").addEventListener("click", () => save(true));

  document.addEventListener("keydown", (event) => {
    if (event.target instanceof HTMLInputElement) return;
    const key = event.key.toLowerCase();
    if ((event.ctrlKey || event.metaKey) && key === "z" && !event.shiftKey) { undo(); event.preventDefault(); }
    else if ((event.ctrlKey || event.metaKey) && (key === "y" || (key === "z" && event.shiftKey))) { redo(); event.preventDefault(); }
    else if (event.ctrlKey || event.metaKey || event.altKey) return;
    else if (key === "+" || key === "=") zoomCentre(ZOOM_STEP);
    else if (key === "-") zoomCentre(1 / ZOOM_STEP);
    else if (key === "0") fit();
    else if (key === "escape") { model.selected = null; render(); }
  });

  new ResizeObserver(() => resizeCanvas()).observe(viewer);

  window.annotator = {
    ready: false,
    atlasToScreen: atlasToScreen,
    screenToAtlas: screenToAtlas,
    centreOn: centreOn,
    get view() { return { scale: model.view.scale, x: model.view.x, y: model.view.y }; },
    get annotations() { return model.annotations.map((a) => ({ id: a.id, instance: a.instance, corners: copyCorners(a.corners) })); },
    get drawn() { return JSON.parse(JSON.stringify(model.drawn)); },
    get finished() { return model.finished; },
    get state() { return model.server; },
  };

  load().catch((error) => showMessage("", String(error)));
})();
