#!/usr/bin/env bash
# Rebuilds anticipax/_src/viz/vendor/three.min.js, the three.js the viewer page inlines, from the npm
# registry at the versions package-lock.json pins: `bash tools/three/build.sh` (needs Node.js and
# npm; the package itself needs neither). entry.js names the parts of three.js the viewer uses;
# esbuild keeps those and what they need, minified, as one script that sets globalThis.THREE.
set -euo pipefail
cd "$(dirname "$0")"
npm ci --no-audit --no-fund --ignore-scripts
version=$(node -p 'require("./node_modules/three/package.json").version')
out=../../anticipax/_src/viz/vendor/three.min.js
{
  printf '/* three.js %s (https://threejs.org), the parts the anticipax viewer uses, bundled by\n' "$version"
  printf '   tools/three/build.sh. The MIT License:\n\n'
  sed 's/^/   /' node_modules/three/LICENSE
  printf '*/\n'
} > "$out.tmp"
npx esbuild entry.js --bundle --minify --format=iife --global-name=THREE --legal-comments=none \
  --target=es2020 --log-level=warning >> "$out.tmp"
mv "$out.tmp" "$out"
echo "wrote $out (three.js $version, $(wc -c < "$out") bytes)"
