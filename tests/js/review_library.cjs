#!/usr/bin/env node
// Drive a library index.html served by `castex review` in headless Debian Chromium (playwright-core):
// wait for the page to load the saved decisions, read the rows (order, qa flags, diagnostic images),
// reject one asset with a note and a new prompt, approve another, and print JSON
// {before: [rows], after: [rows], status, errors}.
// Usage: node review_library.cjs URL REJECT_ID APPROVE_ID NOTE NEW_PROMPT
"use strict";
const fs = require("fs");
const os = require("os");
const path = require("path");
const { chromium } = require("playwright-core");

(async () => {
  const [url, rejectId, approveId, note, prompt] = process.argv.slice(2);
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), "castex-review-"));
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium", headless: true,
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"],
  });
  const errors = [];
  const rows = (page) => page.evaluate(() => [...document.querySelectorAll("tr.asset")].map((r) => ({
    id: r.dataset.id, status: r.dataset.status, decision: r.querySelector(".decision").textContent.trim(),
    flags: [...r.querySelectorAll("[data-flag]")].map((f) => f.textContent.trim()),
    images: [...r.querySelectorAll("img.diag")].map((i) => ({ src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0 })),
  })));
  try {
    const page = context.pages()[0] || (await context.newPage());
    page.on("pageerror", (e) => errors.push("pageerror: " + e.message));
    page.on("console", (m) => { if (m.type() === "error") errors.push("console: " + m.text()); });
    await page.goto(url, { waitUntil: "load", timeout: 30000 });
    await page.waitForFunction(() => document.body.getAttribute("data-review") === "ready", null, { timeout: 30000 });
    const before = await rows(page);
    // sort by name, then back to worst first, through the headers
    await page.click('th[data-key="name"]');
    const byName = (await rows(page)).map((r) => r.id);
    await page.click('th[data-key="severity"]');
    const bySeverity = (await rows(page)).map((r) => r.id);
    const row = page.locator(`tr.asset[data-id="${rejectId}"]`);
    await row.locator("textarea.note").fill(note);
    await row.locator("input.new-prompt").fill(prompt);
    await row.locator("button.reject").click();
    await page.waitForFunction((id) => document.querySelector(`tr.asset[data-id="${id}"] .decision`).textContent.trim() === "rejected", rejectId, { timeout: 15000 });
    await page.locator(`tr.asset[data-id="${approveId}"] button.approve`).click();
    await page.waitForFunction((id) => document.querySelector(`tr.asset[data-id="${id}"] .decision`).textContent.trim() === "approved", approveId, { timeout: 15000 });
    await page.reload({ waitUntil: "load" });  // what the server saved, read back
    await page.waitForFunction(() => document.body.getAttribute("data-review") === "ready", null, { timeout: 30000 });
    const after = await rows(page);
    console.log(JSON.stringify({ before, byName, bySeverity, after, status: await page.textContent("#review-status"), errors }));
  } finally {
    await context.close();
    fs.rmSync(userDataDir, { recursive: true, force: true });
  }
})().catch((e) => { console.error(e); process.exit(1); });
