#!/usr/bin/env bash
# Reproduces three.min.js and LICENSE beside this script: three.js 0.187.0 with its OrbitControls,
# bundled by esbuild 0.28.2 into one classic script that defines the global THREE (the report's 3D
# view inlines it: a single offline file). Needs node and npm; nothing stays behind but the two files.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cd "$tmp"
npm init -y >/dev/null
npm install --silent --no-audit --no-fund three@0.187.0 esbuild@0.28.2
cat > entry.js <<'JS'
export * from "three";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
JS
npx esbuild entry.js --bundle --minify --format=iife --global-name=THREE --legal-comments=eof --log-level=warning --outfile="$here/three.min.js"
cp node_modules/three/LICENSE "$here/LICENSE"
