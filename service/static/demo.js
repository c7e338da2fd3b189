// The LLGD demo page: send the chosen image and prompt to POST /grasp (same origin), draw
// the answer's corners on the canvas as grasp papers draw them, and show the timings.
// No framework and no build step. State for tests and curious users: window.llgdDemo.
"use strict";

const JAW = "rgb(230, 40, 40)";      // edges 1-2 and 3-0 (the fingers), as llgd_client.draw
const OPENING = "rgb(40, 120, 255)"; // edges 0-1 and 2-3 (the opening)
const MIN_SIDE = 480;                // small images are enlarged so the lines stay legible

const $ = (id) => document.getElementById(id);
const state = { file: null, image: null, scale: 1, drawn: 0, answer: null, error: null };
window.llgdDemo = state;

function setStatus(text, isError) {
  $("status").textContent = text;
  $("status").classList.toggle("error", Boolean(isError));
}

// Show the picture, enlarged by an integer factor when small (pixels kept sharp).
function paintImage() {
  const canvas = $("canvas");
  const img = state.image;
  const k = Math.max(1, Math.ceil(MIN_SIDE / Math.max(1, Math.min(img.naturalWidth, img.naturalHeight))));
  state.scale = k;
  canvas.width = img.naturalWidth * k;
  canvas.height = img.naturalHeight * k;
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
  return ctx;
}

// Image pixel (x, y) -> canvas point: pixel centres line up after enlarging by k.
function toCanvas([x, y]) {
  const k = state.scale;
  return [(x + 0.5) * k, (y + 0.5) * k];
}

function drawGrasps(grasps) {
  const ctx = paintImage();
  const canvas = $("canvas");
  const line = Math.max(2, Math.round(Math.min(canvas.width, canvas.height) / 240));
  ctx.lineCap = "round";
  // Worst first, so the best grasp is on top where rectangles overlap.
  for (let rank = grasps.length; rank >= 1; rank--) {
    const p = grasps[rank - 1].corners.map(toCanvas);
    const edges = [[1, 2, JAW], [3, 0, JAW], [0, 1, OPENING], [2, 3, OPENING]];
    for (const [width, colour] of [[line + 2, "black"], [line, null]]) {
      for (const [a, b, edgeColour] of edges) {
        ctx.strokeStyle = colour || edgeColour;
        ctx.lineWidth = width;
        ctx.beginPath();
        ctx.moveTo(...p[a]);
        ctx.lineTo(...p[b]);
        ctx.stroke();
      }
    }
    // The rank sits above the rectangle's top corner, off the lines it labels.
    const top = p.reduce((a, b) => (b[1] < a[1] ? b : a));
    const size = Math.max(12, 6 * line);
    const [cx, cy] = [top[0], Math.max(size / 2 + 2, top[1] - 4 * line)];
    ctx.font = `bold ${size}px sans-serif`;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.lineWidth = 3;
    ctx.strokeStyle = "black";
    ctx.strokeText(String(rank), cx, cy);
    ctx.fillStyle = "white";
    ctx.fillText(String(rank), cx, cy);
  }
  state.drawn = grasps.length;
  canvas.dataset.graspsDrawn = String(grasps.length);
}

function fillTable(id, rows) {
  const table = $(id);
  const body = table.querySelector("tbody");
  body.replaceChildren(...rows.map((cells) => {
    const tr = document.createElement("tr");
    for (const cell of cells) {
      const td = document.createElement("td");
      td.textContent = cell;
      tr.append(td);
    }
    return tr;
  }));
  table.hidden = rows.length === 0;
}

function showAnswer(answer) {
  drawGrasps(answer.grasps);
  fillTable("grasps", answer.grasps.map((g, i) =>
    [i + 1, g.x.toFixed(1), g.y.toFixed(1), g.width.toFixed(1), g.height.toFixed(1), g.angle.toFixed(1), g.score.toFixed(2)]));
  fillTable("timings", Object.entries(answer.timing_ms).map(([stage, ms]) => [stage, ms.toFixed(2)]));
  const found = answer.found
    ? `${answer.grasps.length} grasp(s), presence ${answer.presence.toFixed(3)}`
    : `target not found (presence ${answer.presence.toFixed(3)})`;
  setStatus(`${found}; ${answer.steps} steps, seed ${answer.seed}, ${answer.timing_ms.total.toFixed(1)} ms on the server ` +
            `(${answer.model.name} ${answer.model.version})`);
}

async function submit(event) {
  event.preventDefault();
  if (!state.file) { setStatus("Choose an image first.", true); return; }
  const body = new FormData();
  body.append("image", state.file);
  body.append("prompt", $("prompt").value);
  body.append("steps", $("steps").value);
  body.append("num_grasps", $("num-grasps").value);
  if ($("seed").value.trim() !== "") body.append("seed", $("seed").value.trim());
  const key = $("api-key").value.trim();
  sessionStorage.setItem("llgd-api-key", key); // this tab only; gone when it closes
  const headers = key ? { Authorization: `Bearer ${key}` } : {};
  $("submit").disabled = true;
  setStatus("Asking the service...");
  state.answer = null;
  state.error = null;
  try {
    const response = await fetch("/grasp", { method: "POST", body, headers });
    const json = await response.json().catch(() => null);
    if (!response.ok) {
      const err = (json && json.error) || { code: `http_${response.status}`, message: response.statusText, request_id: "" };
      state.error = err;
      paintImage();
      state.drawn = 0;
      $("canvas").dataset.graspsDrawn = "0";
      const hint = err.code === "unauthorized" ? " Fill in the API key field." : "";
      setStatus(`HTTP ${response.status} ${err.code}: ${err.message}.${hint} (request ${err.request_id})`, true);
      return;
    }
    state.answer = json;
    showAnswer(json);
  } catch (exc) {
    state.error = { code: "connection_failed", message: String(exc) };
    setStatus(`No answer from the service: ${exc}`, true);
  } finally {
    $("submit").disabled = false;
  }
}

function useFile(file) {
  if (!file) return;
  const img = new Image();
  img.onload = () => {
    if (state.image) URL.revokeObjectURL(state.image.src); // the previous picture's memory
    state.file = file;
    state.image = img;
    state.drawn = 0;
    $("canvas").dataset.graspsDrawn = "0";
    paintImage();
    $("drop-text").textContent = `${file.name} (${img.naturalWidth}×${img.naturalHeight})`;
    $("submit").disabled = false;
    setStatus("Ready: type a prompt and find grasps.");
  };
  img.onerror = () => {
    URL.revokeObjectURL(img.src);
    setStatus(`${file.name} is not an image this browser can show.`, true);
  };
  img.src = URL.createObjectURL(file);
}

document.addEventListener("DOMContentLoaded", () => {
  const drop = $("drop");
  $("api-key").value = sessionStorage.getItem("llgd-api-key") || "";
  $("image").addEventListener("change", (e) => useFile(e.target.files[0]));
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    useFile(e.dataTransfer.files[0]);
  });
  $("form").addEventListener("submit", submit);
});
