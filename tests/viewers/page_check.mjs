// node tests/viewers/page_check.mjs PAGE.html SHOT.png: open a local page in headless Chromium,
// save a screenshot, and print one JSON line: the console errors, the images that did not load,
// the number of images, and the page's title.
import puppeteer from "puppeteer-core";
import { pathToFileURL } from "node:url";

const [page_path, shot] = process.argv.slice(2);
const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--allow-file-access-from-files"],
});
try {
  const page = await browser.newPage();
  const errors = [];
  page.on("console", (message) => { if (message.type() === "error") errors.push(message.text()); });
  page.on("pageerror", (error) => errors.push(String(error)));
  await page.setViewport({ width: 1280, height: 800 });
  await page.goto(pathToFileURL(page_path).href, { waitUntil: "load" });
  const images = await page.evaluate(() =>
    [...document.images].map((i) => ({ src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0 })));
  await page.screenshot({ path: shot, fullPage: true });
  console.log(JSON.stringify({
    title: await page.title(), errors, images: images.length,
    broken: images.filter((i) => !i.ok).map((i) => i.src),
  }));
} finally {
  await browser.close();
}
