// Copies the vendored libraries from node_modules into web/vendor/ (run after `npm ci`):
//   node tools/vendor.mjs
// The console loads them as plain ES modules (import map in index.html); nothing is bundled.
import { copyFileSync, mkdirSync, readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const web = join(dirname(fileURLToPath(import.meta.url)), '..');
const nm = join(web, 'node_modules');
const files = [
  ['three/build/three.module.js', 'three/three.module.js'],
  ['three/build/three.core.js', 'three/three.core.js'],
  ['three/examples/jsm/loaders/STLLoader.js', 'three/addons/STLLoader.js'],
  ['three/examples/jsm/controls/OrbitControls.js', 'three/addons/OrbitControls.js'],
  ['three/LICENSE', 'three/LICENSE'],
];
for (const [from, to] of files) {
  const dst = join(web, 'vendor', to);
  mkdirSync(dirname(dst), { recursive: true });
  copyFileSync(join(nm, from), dst);
}
const version = JSON.parse(readFileSync(join(nm, 'three/package.json'), 'utf8')).version;
console.log(`vendored three ${version}`);
