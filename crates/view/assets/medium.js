// The water in the browser: each splat's colour is taken through the medium along its own
// camera depth, c' = c exp(-beta_D z) + B_inf (1 - exp(-beta_B z)), and the background is
// B_inf. Our CPU renderer (nemosplat_scene::scene4d::form_coverage) applies the formation
// model per pixel, to the composited colour at the composited (expected) depth and with the
// per-pixel beta maps; here the frame's mean betas are used and the medium acts per splat
// before blending. The two agree where the splats along a ray lie at about one depth.
import * as THREE from "three";
import { dyno } from "@sparkjsdev/spark";

export function waterModifier() {
  const uniforms = {
    camPos: dyno.dynoVec3(new THREE.Vector3(0, 0, 0)),
    camFwd: dyno.dynoVec3(new THREE.Vector3(0, 0, 1)),
    betaD: dyno.dynoVec3(new THREE.Vector3(0, 0, 0)),
    betaB: dyno.dynoVec3(new THREE.Vector3(0, 0, 0)),
    bInf: dyno.dynoVec3(new THREE.Vector3(0, 0, 0)),
    // 1: through the water; 0: the restored colour J.
    on: dyno.dynoFloat(1),
  };
  const modifier = dyno.dynoBlock({ gsplat: dyno.Gsplat }, { gsplat: dyno.Gsplat }, ({ gsplat }) => {
    const parts = dyno.splitGsplat(gsplat).outputs;
    const rel = dyno.sub(parts.center, uniforms.camPos);
    const z = dyno.max(dyno.dot(rel, uniforms.camFwd), dyno.dynoConst("float", 0));
    const td = dyno.exp(dyno.neg(dyno.mul(uniforms.betaD, z)));
    const tb = dyno.exp(dyno.neg(dyno.mul(uniforms.betaB, z)));
    const one = dyno.dynoConst("vec3", new THREE.Vector3(1, 1, 1));
    const hazy = dyno.add(dyno.mul(parts.rgb, td), dyno.mul(uniforms.bInf, dyno.sub(one, tb)));
    const rgb = dyno.mix(parts.rgb, hazy, uniforms.on);
    return { gsplat: dyno.combineGsplat({ gsplat, rgb }) };
  });
  return { modifier, uniforms };
}

// Sets the uniforms for a camera (a THREE.Camera whose world matrix is current) and a frame's
// medium ({ beta_d, beta_b, b_inf }).
export function setWater(uniforms, camera, frame, on) {
  camera.updateMatrixWorld();
  uniforms.camPos.value.setFromMatrixPosition(camera.matrixWorld);
  // three.js cameras look down their -z axis.
  uniforms.camFwd.value.set(0, 0, -1).transformDirection(camera.matrixWorld);
  uniforms.betaD.value.fromArray(frame.beta_d);
  uniforms.betaB.value.fromArray(frame.beta_b);
  uniforms.bInf.value.fromArray(frame.b_inf);
  uniforms.on.value = on ? 1 : 0;
}
