// Open the API docs (/docs, Swagger UI) in headless Chromium with every request that
// does not go to the server itself aborted (the network "cut off"), and report as one JSON
// object on stdout what rendered. Run by tests/clients/test_viewer_browser.py.
//
//   node clients/web/e2e/docs.mjs '{"url": "http://127.0.0.1:8765/docs", "screenshot": "docs.png"}'
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const opts = { executable: "/usr/bin/chromium", timeoutMs: 30000, ...JSON.parse(process.argv[2] || "{}") };
const report = { ok: false, blocked: [], requests: [], console: [] };
const userDataDir = mkdtempSync(join(tmpdir(), "posecast-chromium-"));
let context;
try {
  context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: opts.executable,
    headless: true,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
      "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"],
    viewport: { width: 1200, height: 900 },
    timeout: opts.timeoutMs,
  });
  const origin = new URL(opts.url).origin;
  await context.route("**/*", (route) => {
    const u = route.request().url();
    if (u.startsWith(origin + "/")) {
      report.requests.push(u.slice(origin.length));
      return route.continue();
    }
    report.blocked.push(u);
    return route.abort("internetdisconnected");
  });
  const page = context.pages()[0] || (await context.newPage());
  page.setDefaultTimeout(opts.timeoutMs);
  page.on("pageerror", (e) => report.console.push(`pageerror: ${e.message}`));
  page.on("console", (m) => { if (m.type() === "error") report.console.push(`error: ${m.text()}`); });
  await page.goto(opts.url);
  await page.waitForSelector(".opblock", { state: "attached" });
  report.operations = await page.$$eval(".opblock-summary-path", (els) => els.map((e) => e.textContent.trim()));
  report.title = await page.$eval(".info .title", (e) => e.textContent.trim());
  if (opts.screenshot) await page.screenshot({ path: opts.screenshot, fullPage: false });
  report.ok = true;
} catch (e) {
  report.error = String(e && e.stack || e);
} finally {
  if (context) await context.close();
  rmSync(userDataDir, { recursive: true, force: true });
  console.log(JSON.stringify(report));
}
