#!/usr/bin/env bash
# Refresh the three.js bundle that `mcube view` serves (src/mcube/render/view_static/vendor/).
#
# Development only: the bundle is committed, so installing or running mcube
# never fetches anything. This fetches three and esbuild from npm into a temp
# folder, bundles only the names listed in THREE_EXPORTS (plus
# TrackballControls from examples/jsm) into one minified ES module, and copies
# three's LICENSE beside it. Versions are pinned here and recorded in
# vendor/VERSION; bump them here and rerun:
#   bash scripts/vendor_three.sh
set -euo pipefail
THREE_VERSION=0.187.0
ESBUILD_VERSION=0.28.2
# Everything view.js imports from "three" (keep in step with view.js).
THREE_EXPORTS="AmbientLight BufferAttribute BufferGeometry CanvasTexture Color ColorManagement DirectionalLight
DoubleSide Float32BufferAttribute Group LinearSRGBColorSpace LineBasicMaterial LineSegments Mesh MeshPhongMaterial
PerspectiveCamera Scene Sprite SpriteMaterial Vector3 WebGLRenderer"

cd "$(dirname "$0")/.."
dest=src/mcube/render/view_static/vendor
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm init -y >/dev/null && npm install --no-audit --no-fund --silent \
  "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION" >/dev/null)
{
  echo "export { $(echo $THREE_EXPORTS | tr ' ' ',') } from 'three';"
  echo "export { TrackballControls } from 'three/addons/controls/TrackballControls.js';"
} > "$work/entry.js"
mkdir -p "$dest"
"$work/node_modules/.bin/esbuild" "$work/entry.js" --bundle --format=esm --minify --legal-comments=inline \
  --log-level=warning --outfile="$dest/three-bundle.min.js"
cp "$work/node_modules/three/LICENSE" "$dest/LICENSE.three.txt"
cat > "$dest/VERSION" <<V
three $THREE_VERSION (npm), bundled with esbuild $ESBUILD_VERSION by scripts/vendor_three.sh
exports: $(echo $THREE_EXPORTS) TrackballControls
V
ls -l "$dest"
