// node tests/viewers/report_check.mjs PAGE.html [LOADS]: open a batch report (m3d/batch/report.py)
// from file:// in headless Chromium and print one JSON line of what a person would meet:
// - requests: every URL the page asked for (all should lie in the page's folder), errors, images
//   and the images that did not load;
// - load_ms: the time to the load event of each of LOADS fresh loads (default 1);
// - turn: the first turntable's frame and a screenshot of it before and after a drag of 50 px
//   to the right, and after the left arrow key, and whether what it shows changed;
// - sweeps: the rows and columns of each sweep's table and the cards in its cells;
// - filter: the cards shown when the status filter is set to each status;
// - sorted: the IoU of the list's cards after "IoU, best first".
import puppeteer from "puppeteer-core";
import { dirname } from "node:path";
import { pathToFileURL } from "node:url";

const [pagePath, loadsArg] = process.argv.slice(2);
const url = pathToFileURL(pagePath).href;
const folder = pathToFileURL(dirname(pagePath)).href + "/";
const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox"],
});
try {
  const loadMs = [];
  for (let i = 0; i < Number(loadsArg ?? 1); i++) {
    const page = await browser.newPage();
    await page.goto(url, { waitUntil: "load" });
    loadMs.push(await page.evaluate(() => performance.getEntriesByType("navigation")[0].loadEventEnd));
    await page.close();
  }
  const page = await browser.newPage();
  const requests = [], errors = [];
  page.on("request", (request) => requests.push(request.url()));
  page.on("console", (message) => { if (message.type() === "error") errors.push(message.text()); });
  page.on("pageerror", (error) => errors.push(String(error)));
  await page.setViewport({ width: 1280, height: 900 });
  await page.goto(url, { waitUntil: "load" });
  const images = await page.evaluate(() =>
    [...document.images].map((i) => ({ src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0 })));

  const turn = await page.$(".turn");
  let turned = null;
  if (turn) {
    const state = () => turn.evaluate((t) => ({
      frame: Number(t.dataset.frame), views: Number(t.dataset.views), left: t.querySelector("img").style.left,
    }));
    const before = await state();
    const shotBefore = Buffer.from(await turn.screenshot());
    const box = await turn.boundingBox();
    const [x, y] = [box.x + box.width / 2, box.y + box.height / 2];
    await page.mouse.move(x, y);
    await page.mouse.down();
    for (let dx = 10; dx <= 50; dx += 10) await page.mouse.move(x + dx, y);
    await page.mouse.up();
    const dragged = await state();
    const shotDragged = Buffer.from(await turn.screenshot());
    await page.keyboard.press("ArrowLeft");
    const keyed = await state();
    turned = { before, dragged, keyed, shown_changed: !shotBefore.equals(shotDragged) };
  }
  const sweeps = await page.evaluate(() => [...document.querySelectorAll(".sweep")].map((s) => {
    const table = s.querySelector("table");
    return {
      rows: table.tBodies[0].rows.length,
      columns: table.tHead.rows[0].cells.length - 1,
      cards: [...table.tBodies[0].rows].map((r) => [...r.cells].slice(1).map((c) => c.querySelectorAll(".card").length)),
      bases: s.querySelectorAll(".sweep-base .card").length,
    };
  }));
  const filter = {};
  const statuses = await page.evaluate(() => [...document.querySelectorAll("#status option")].map((o) => o.value));
  for (const status of statuses) {
    await page.select("#status", status);
    filter[status || "every"] = await page.evaluate(() =>
      [...document.querySelectorAll(".card")].filter((c) => c.offsetParent !== null).map((c) => c.dataset.status));
  }
  await page.select("#status", "");
  await page.evaluate(() => [...document.querySelectorAll("button")].find((b) => b.textContent.startsWith("IoU")).click());
  const sorted = await page.evaluate(() => [...document.querySelectorAll(".grid .card")].map((c) => c.dataset.iou));
  console.log(JSON.stringify({
    folder, requests, outside: requests.filter((r) => !r.startsWith(folder)), errors,
    images: images.length, broken: images.filter((i) => !i.ok).map((i) => i.src),
    load_ms: loadMs, turn: turned, sweeps, filter, sorted,
  }));
} finally {
  await browser.close();
}
