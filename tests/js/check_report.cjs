#!/usr/bin/env node
// Open a castex report.html in headless Debian Chromium (playwright-core, no network)
// and check the <model-viewer> element: wait for it to report the model loaded,
// screenshot it, and print JSON {loaded, status, viewerLoadedProp, errors, screenshot}.
// Usage: node check_report.cjs REPORT_HTML SCREENSHOT_PNG [TIMEOUT_MS]
"use strict";
const fs = require("fs");
const os = require("os");
const path = require("path");
const { chromium } = require("playwright-core");

(async () => {
  const [report, shot, timeoutArg] = process.argv.slice(2);
  if (!report || !shot) {
    console.error("usage: node check_report.cjs REPORT_HTML SCREENSHOT_PNG [TIMEOUT_MS]");
    process.exit(2);
  }
  const timeout = Number(timeoutArg || 60000);
  const executablePath = process.env.CHROMIUM || "/usr/bin/chromium";
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), "castex-chromium-"));
  const t0 = Date.now();
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath,
    headless: true,
    offline: true, // network off: the report must work without a CDN
    viewport: { width: 800, height: 700 },
    args: [
      "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
      "--disable-component-update", "--no-first-run",
      // WebGL without a GPU: SwiftShader through ANGLE (Chromium no longer falls back to it by itself)
      "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    ],
  });
  const errors = [];
  const requests = [];
  try {
    const page = context.pages()[0] || (await context.newPage());
    page.on("pageerror", (e) => errors.push("pageerror: " + e.message));
    page.on("console", (m) => { if (m.type() === "error") errors.push("console: " + m.text()); });
    page.on("request", (r) => { const u = r.url(); if (!u.startsWith("file:") && !u.startsWith("data:") && !u.startsWith("blob:")) requests.push(u); });
    const tLaunch = Date.now() - t0;
    await page.goto("file://" + path.resolve(report), { waitUntil: "load", timeout });
    let state = null;
    try {
      await page.waitForFunction(() => {
        const s = document.body.getAttribute("data-viewer");
        return s === "loaded" || s === "error";
      }, null, { timeout, polling: 200 });
      state = await page.evaluate(() => document.body.getAttribute("data-viewer"));
    } catch (e) {
      state = "timeout";
    }
    const info = await page.evaluate(() => {
      const v = document.querySelector("model-viewer");
      return {
        defined: !!customElements.get("model-viewer"),
        loadedProp: v ? !!v.loaded : null,
        modelIsVisible: v ? !!v.modelIsVisible : null,
        statusText: (document.getElementById("viewer-status") || {}).textContent || null,
        images: [...document.images].map((i) => ({ src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0 })),
      };
    });
    // let a few frames render after the load event before the screenshot
    await page.waitForTimeout(500);
    const viewer = await page.$("model-viewer");
    if (viewer) await viewer.screenshot({ path: shot });
    process.stdout.write(JSON.stringify({ state, ...info, launchMs: tLaunch, totalMs: Date.now() - t0, errors, externalRequests: requests, screenshot: shot }) + "\n");
  } finally {
    await context.close();
    fs.rmSync(userDataDir, { recursive: true, force: true });
  }
})().catch((err) => {
  console.error(String(err && err.stack ? err.stack : err));
  process.exit(1);
});
