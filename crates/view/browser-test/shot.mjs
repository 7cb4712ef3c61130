// Loads `nemosplat view` pages in Debian's headless Chromium and saves their canvas as PNG.
// Usage: node shot.mjs BASE_URL OUT_DIR QUERY... (each QUERY like "frame=3&water=on&ui=off";
// the file is OUT_DIR/<frame>-<water>.png, the canvas alone with ui=off, else the whole page as
// OUT_DIR/<frame>-<water>-page.png). Exits non-zero naming the page that failed.
import { chromium } from "playwright-core";
import { mkdirSync, writeFileSync } from "node:fs";

const [base, outDir, ...queries] = process.argv.slice(2);
if (!base || !outDir || queries.length === 0) {
  console.error("usage: node shot.mjs BASE_URL OUT_DIR QUERY...");
  process.exit(2);
}
mkdirSync(outDir, { recursive: true });
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: [
    "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
  ],
});
let failed = 0;
try {
  for (const q of queries) {
    const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
    const logs = [];
    page.on("console", (m) => logs.push(`${m.type()}: ${m.text()}`));
    page.on("pageerror", (e) => logs.push(`pageerror: ${e.message}`));
    const url = `${base}/?${q}`;
    try {
      await page.goto(url);
      await page.waitForFunction(() => window.__nemosplatReady || window.__nemosplatError, null, { timeout: 120000 });
      const err = await page.evaluate(() => window.__nemosplatError);
      if (err) throw new Error(err);
      const p = new URLSearchParams(q);
      const file = `${outDir}/${p.get("frame") ?? 0}-${p.get("water") ?? "on"}.png`;
      if (p.get("ui") === "off") {
        // The canvas's own pixels (the page keeps its drawing buffer), at the input's size.
        const url64 = await page.evaluate(() => window.__nemosplatCanvas());
        writeFileSync(file, Buffer.from(url64.split(",")[1], "base64"));
      } else {
        // The whole page with its controls (for the README).
        await page.screenshot({ path: file.replace(".png", "-page.png"), timeout: 120000 });
      }
      console.log(`${url} -> ${file} (${logs.filter((l) => l.includes(" in ")).join("; ")})`);
    } catch (e) {
      failed += 1;
      console.error(`${url}: ${e.message}\n${logs.join("\n")}`);
    }
    await page.close();
  }
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
