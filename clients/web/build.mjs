// Build the viewer into server/posecast/static (served by `posecast serve` at /):
// the page's own modules from src/, and three.js plus the two addons it uses, copied
// from node_modules (run `npm ci` first), and Swagger UI's bundle for /docs. No bundler: the page loads ES modules through
// an import map. The output is generated, git-ignored and rebuilt by `make web`.
import { cpSync, existsSync, mkdirSync, readFileSync, readdirSync, rmSync, writeFileSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const out = process.argv[2] || join(here, "..", "..", "server", "posecast", "static");
const three = join(here, "node_modules", "three");
if (!existsSync(join(three, "package.json"))) {
  console.error("posecast web build: node_modules/three is missing: run `npm ci` in clients/web first");
  process.exit(1);
}
const version = JSON.parse(readFileSync(join(three, "package.json"), "utf-8")).version;
const pinned = JSON.parse(readFileSync(join(here, "package.json"), "utf-8")).dependencies.three;
if (version !== pinned) {
  console.error(`posecast web build: node_modules has three ${version}, package.json pins ${pinned}: run npm ci`);
  process.exit(1);
}

rmSync(out, { recursive: true, force: true });
mkdirSync(out, { recursive: true });
for (const f of readdirSync(join(here, "src"))) cpSync(join(here, "src", f), join(out, f));
const vendor = join(out, "vendor", "three");
const copies = [
  ["build/three.module.js", "three.module.js"],
  ["build/three.core.js", "three.core.js"],
  ["examples/jsm/controls/OrbitControls.js", "addons/controls/OrbitControls.js"],
  ["examples/jsm/loaders/BVHLoader.js", "addons/loaders/BVHLoader.js"],
  ["LICENSE", "LICENSE"],
];
for (const [src, dst] of copies) {
  mkdirSync(dirname(join(vendor, dst)), { recursive: true });
  cpSync(join(three, src), join(vendor, dst));
}
// Swagger UI for /docs, served from here so that the API docs render offline (no CDN).
const swagger = join(here, "node_modules", "swagger-ui-dist");
if (!existsSync(join(swagger, "package.json"))) {
  console.error("posecast web build: node_modules/swagger-ui-dist is missing: run `npm ci` in clients/web first");
  process.exit(1);
}
const swaggerVersion = JSON.parse(readFileSync(join(swagger, "package.json"), "utf-8")).version;
for (const f of ["swagger-ui-bundle.js", "swagger-ui.css", "favicon-32x32.png", "LICENSE", "NOTICE"]) {
  mkdirSync(join(out, "vendor", "swagger-ui"), { recursive: true });
  cpSync(join(swagger, f), join(out, "vendor", "swagger-ui", f));
}
writeFileSync(
  join(out, "BUILD.json"),
  JSON.stringify(
    { three: version, "swagger-ui": swaggerVersion, files: readdirSync(join(here, "src")).sort() },
    null,
    2,
  ) + "\n",
);
console.log(`posecast web build: ${out} (three ${version})`);
