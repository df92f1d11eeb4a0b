// node tests/viewers/threejs_view.mjs DIR FILE...: serve tests/viewers and DIR on localhost, open
// view.html for each FILE in headless Chromium (software WebGL) and print its report as one
// JSON line. tests/viewers/check.py writes the files and reads these lines. With SHOTS=DIR in the
// environment, each page also shows a 512 x 512 view from the front right, saved as DIR/FILE.png.
import { createServer } from "node:http";
import { readFile } from "node:fs/promises";
import { basename, extname, join, normalize } from "node:path";
import { fileURLToPath } from "node:url";
import puppeteer from "puppeteer-core";

const here = fileURLToPath(new URL(".", import.meta.url));
const [folder, ...files] = process.argv.slice(2);
const types = { ".html": "text/html", ".js": "text/javascript", ".png": "image/png" };

const server = createServer(async (request, response) => {
  const path = decodeURIComponent(new URL(request.url, "http://x").pathname);
  const file = path.startsWith("/files/") ? join(folder, path.slice(7)) : join(here, normalize(path));
  try {
    const body = await readFile(file);
    response.writeHead(200, { "content-type": types[extname(file)] ?? "application/octet-stream" });
    response.end(request.method === "HEAD" ? undefined : body);
  } catch {
    response.writeHead(404).end();
  }
});
await new Promise((done) => server.listen(0, "127.0.0.1", done));
const port = server.address().port;
const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
});
try {
  for (const file of files) {
    const page = await browser.newPage();
    page.on("pageerror", (error) => console.error(file, String(error)));
    const shot = process.env.SHOTS ? "&shot=512" : "";
    await page.setViewport({ width: 512, height: 512 });
    await page.goto(`http://127.0.0.1:${port}/view.html?file=${encodeURIComponent(file)}${shot}`);
    await page.waitForFunction("window.report !== undefined", { timeout: 60000 });
    if (shot) await page.screenshot({ path: join(process.env.SHOTS, basename(file) + ".png") });
    console.log("M3D " + JSON.stringify(await page.evaluate("window.report")));
    await page.close();
  }
} finally {
  await browser.close();
  server.close();
}
