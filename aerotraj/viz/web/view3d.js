// The report's 3D view (aerotraj/report_view3d.py writes its data and legend): the model as points
// coloured by height or by error against the truth, the flight paths as lines, the recalibration
// points as spheres. OrbitControls: left drag turns, right drag pans, the wheel zooms. Renders on
// demand (each change of the camera or the colouring); sets data-ready on #view3d once drawn.
(function () {
  const box = document.getElementById("view3d");
  const data = JSON.parse(document.getElementById("view3d-data").textContent);
  const bytes = (b64) => {
    const s = atob(b64), u = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) u[i] = s.charCodeAt(i);
    return u.buffer;
  };
  const xyz = (b64) => new THREE.BufferAttribute(new Float32Array(bytes(b64)), 3);

  // The colours are the page's sRGB as written (matplotlib's colour maps, the legend's): no conversion.
  THREE.ColorManagement.enabled = false;
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true });
  } catch (e) {
    box.querySelector(".view3d-msg").textContent = "The 3D view needs WebGL: " + e.message;
    console.error(e);
    return;
  }
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setSize(box.clientWidth, box.clientHeight);
  box.prepend(renderer.domElement);

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(data.background);
  const cloud = new THREE.BufferGeometry();
  cloud.setAttribute("position", xyz(data.points));
  const colours = {};
  for (const [name, b64] of Object.entries(data.colours)) {
    colours[name] = new THREE.BufferAttribute(new Uint8Array(bytes(b64)), 3, true);
  }
  cloud.setAttribute("color", colours.height);
  scene.add(new THREE.Points(cloud, new THREE.PointsMaterial({ size: data.point_px, sizeAttenuation: false, vertexColors: true })));
  for (const path of data.paths) {
    const line = new THREE.BufferGeometry();
    line.setAttribute("position", xyz(path.xyz));
    scene.add(new THREE.Line(line, new THREE.LineBasicMaterial({ color: path.colour })));
  }
  const ball = new THREE.SphereGeometry(data.marker_m, 16, 12);
  const mark = new THREE.MeshBasicMaterial({ color: data.marker_colour });
  for (let i = 0; i < data.markers.length; i += 3) {
    const m = new THREE.Mesh(ball, mark);
    m.position.set(data.markers[i], data.markers[i + 1], data.markers[i + 2]);
    scene.add(m);
  }

  // Z is up (ENU); the camera starts south-east of the scene's centre, above it.
  const r = data.radius;
  const camera = new THREE.PerspectiveCamera(45, box.clientWidth / box.clientHeight, r / 1000, r * 50);
  camera.up.set(0, 0, 1);
  camera.position.set(r * 0.75, -r * 1.05, r * 0.75);
  const controls = new THREE.OrbitControls(camera, renderer.domElement);
  const render = () => renderer.render(scene, camera);
  controls.addEventListener("change", render);

  for (const input of box.querySelectorAll("input[name=view3d-colour]")) {
    input.addEventListener("change", () => {
      cloud.setAttribute("color", colours[input.value]);
      for (const key of box.querySelectorAll("[data-colour]")) key.hidden = key.dataset.colour !== input.value;
      render();
    });
  }
  window.addEventListener("resize", () => {
    camera.aspect = box.clientWidth / box.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(box.clientWidth, box.clientHeight);
    render();
  });
  render();
  box.dataset.ready = "1";
})();
