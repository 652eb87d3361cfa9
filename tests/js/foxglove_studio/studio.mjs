// Opens one MCAP in Foxglove Studio 1.48 (@foxglove/studio-base, the last open-source Foxglove,
// MPL-2.0) in headless Chromium, with a Studio-1.x layout, and reports what Studio says about it.
//
//   node tests/js/foxglove_studio/studio.mjs FILE.mcap LAYOUT.json [--shot OUT.png] [--seek F]
//       [--play-ms MS] [--load-ms MS] [--settle-ms MS]
//
// With --shot: waits --load-ms for the file to load, seeks to fraction F of the recording, plays
// for --play-ms (0: stays there), waits --settle-ms and takes a 1600x900 screenshot.
//
// LAYOUT.json is a Studio-1.x layout (`python -m tools.foxglove layout --studio1 ...`).
// Everything is served from 127.0.0.1 by this script; Chromium is started with its background
// networking off, so nothing leaves loopback. Prints JSON on stdout:
//   {"problems": [...], "errors": [...], "source": {"start": ..., "end": ..., "duration": ...}}
// "problems" are the player problems Studio shows in its Problems tab (e.g. a schema it cannot
// parse); "errors" are other console errors and page errors. Exit code 0 when both are empty.
// Needs: node_modules from tests/js/setup.sh and a Chromium ($CHROMIUM, default /usr/bin/chromium).
import http from "node:http";
import fs from "node:fs";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const modules = path.join(here, "..", "node_modules");
const args = process.argv.slice(2);
const opt = (name, dflt) => (args.includes(name) ? args[args.indexOf(name) + 1] : dflt);
const [mcapPath, layoutPath] = args;
if (!mcapPath || !layoutPath) {
  console.error("usage: node studio.mjs FILE.mcap LAYOUT.json [--shot OUT.png] [--seek F]");
  process.exit(2);
}
const shot = opt("--shot", null);
const seek = Number(opt("--seek", "0.5"));
const loadMs = Number(opt("--load-ms", "4000"));
const settleMs = Number(opt("--settle-ms", "6000"));
const playMs = Number(opt("--play-ms", "0"));  // with --shot: play this long from --seek, then pause

const routes = {
  "/": path.join(here, "index.html"),
  "/boot.js": path.join(here, "boot.js"),
  "/react.js": path.join(modules, "react", "umd", "react.production.min.js"),
  "/react-dom.js": path.join(modules, "react-dom", "umd", "react-dom.production.min.js"),
  "/layout.json": path.resolve(layoutPath),
  "/run.mcap": path.resolve(mcapPath),
};
const types = { ".html": "text/html", ".js": "text/javascript", ".json": "application/json",
                ".wasm": "application/wasm", ".png": "image/png", ".ttf": "font/ttf" };

function resolve(urlPath) {
  if (routes[urlPath]) return routes[urlPath];
  if (urlPath.startsWith("/studio/assets/")) {
    const name = path.basename(urlPath);  // no directories below assets/
    return path.join(modules, "@foxglove", "studio-base", "assets", name);
  }
  return null;
}

// A static server with HTTP Range support: Studio's remote-file source reads the MCAP by ranges.
const server = http.createServer((req, res) => {
  const file = resolve(decodeURIComponent(new URL(req.url, "http://127.0.0.1").pathname));
  fs.stat(file ?? "", (err, st) => {
    if (err || !st.isFile()) { res.writeHead(404); res.end(); return; }
    const headers = { "Content-Type": types[path.extname(file)] ?? "application/octet-stream",
                      "Accept-Ranges": "bytes" };
    const m = /bytes=(\d+)-(\d*)/.exec(req.headers.range ?? "");
    if (m) {
      const start = Number(m[1]);
      const end = m[2] ? Math.min(Number(m[2]), st.size - 1) : st.size - 1;
      res.writeHead(206, { ...headers, "Content-Range": `bytes ${start}-${end}/${st.size}`,
                           "Content-Length": end - start + 1 });
      fs.createReadStream(file, { start, end }).pipe(res);
    } else {
      res.writeHead(200, { ...headers, "Content-Length": st.size });
      fs.createReadStream(file).pipe(res);
    }
  });
});
await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
const base = `http://127.0.0.1:${server.address().port}`;

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--use-gl=angle", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
});
const problems = [];
const errors = [];
let source = {};
try {
  const page = await browser.newPage({ viewport: { width: 1600, height: 900 } });
  page.on("console", (msg) => {
    if (msg.type() !== "error") return;
    const text = msg.text();
    if (text.startsWith("Player problem")) problems.push(text);
    else if (!text.startsWith("Failed to load resource")) errors.push(text);  // 404s: e.g. favicon
  });
  page.on("pageerror", (e) => errors.push("pageerror: " + e.message));
  // Studio's user profile: the 3D panel's onboarding tooltip counts as already shown.
  await page.addInitScript(() => localStorage.setItem("studio.profile-data",
    JSON.stringify({ onboarding: { settingsTooltipShownForPanelTypes: ["3D"] } })));
  await page.goto(`${base}/?ds=remote-file&ds.url=${encodeURIComponent(base + "/run.mcap")}&layoutId=dualbeacon`);
  await page.getByText("DURATION").waitFor({ timeout: 60000 });
  const info = await page.locator("text=DURATION >> xpath=../..").innerText();
  source = { text: info.split("\n").filter((s) => s.trim()) };
  await page.waitForTimeout(loadMs);
  if (shot) {
    await page.mouse.click(25, 25);  // collapse the left sidebar (click its open tab again)
    // the playback scrubber (Studio 1.48: a div whose class ends in "-Slider-root")
    const box = await page.locator('div[class*="Slider-root"]').first().boundingBox({ timeout: 5000 });
    if (box) await page.mouse.click(box.x + seek * box.width, box.y + box.height / 2);
    await page.mouse.move(0, 450);
    if (playMs > 0) {
      await page.keyboard.press("Space");  // Studio's play/pause key
      await page.waitForTimeout(playMs);
      await page.keyboard.press("Space");
    }
    await page.waitForTimeout(settleMs);
    await page.screenshot({ path: shot });
  }
} catch (e) {
  errors.push("studio.mjs: " + e.message);
} finally {
  await browser.close();
  server.close();
}
console.log(JSON.stringify({ problems, errors, source }, null, 1));
process.exit(problems.length || errors.length ? 1 : 0);
