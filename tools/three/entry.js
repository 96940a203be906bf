// The parts of three.js the anticipax viewer (anticipax/_src/viz/viewer.js) uses, exposed as one
// global, globalThis.THREE; build.sh bundles them. Name here anything new the viewer uses.
export {
  BufferAttribute, BufferGeometry, CircleGeometry, Color, CylinderGeometry, DirectionalLight, DoubleSide,
  DynamicDrawUsage, GridHelper, Group, HemisphereLight, Line, LineBasicMaterial, LineDashedMaterial, LineSegments,
  Mesh, MeshBasicMaterial, MeshStandardMaterial, PerspectiveCamera, PlaneGeometry, REVISION, Scene, SphereGeometry,
  Vector3, WebGLRenderer,
} from "three";
