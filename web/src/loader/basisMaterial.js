// GPU synthesis of trajectory-basis segments: pos[v] = mean[v] + sum_k coef[c][k] * field[k][v].
//
// The mean is the geometry's `position` attribute, the K+1 fields (the last one all ones, the
// translation) sit in an RGBA float texture, 4 fields per texel, and the frame's 3*(K+1)
// coefficients are a vec3 uniform array. The vertex shader of any three.js material is patched
// (onBeforeCompile) so that lighting and the rest of the material stay as they are; normals
// come from screen-space derivatives (flatShading), since they are not linear in the
// coefficients.

import { DataTexture, FloatType, NearestFilter, RGBAFormat } from 'three';

export const TEXTURE_WIDTH = 2048;

/**
 * Packs the (K+1)*V fields (row k = field k) into an RGBA float texture: vertex v's fields
 * 4j..4j+3 are the texel (v % W, floor(v / W) * J + j), J = ceil((K+1)/4), W = TEXTURE_WIDTH.
 * @param {Float32Array} fields (K+1)*V floats
 * @param {number} k1 K+1
 * @param {number} vertices V
 */
export function fieldTexture(fields, k1, vertices) {
  const J = Math.ceil(k1 / 4);
  const W = Math.min(TEXTURE_WIDTH, vertices);
  const rows = Math.ceil(vertices / W);
  const data = new Float32Array(W * rows * J * 4);
  for (let k = 0; k < k1; k++) {
    const j = k >> 2, ch = k & 3;
    const row = fields.subarray(k * vertices, (k + 1) * vertices);
    for (let v = 0; v < vertices; v++) {
      const x = v % W, y = Math.floor(v / W) * J + j;
      data[(y * W + x) * 4 + ch] = row[v];
    }
  }
  const tex = new DataTexture(data, W, rows * J, RGBAFormat, FloatType);
  tex.minFilter = tex.magFilter = NearestFilter;
  tex.generateMipmaps = false;
  tex.needsUpdate = true;
  return { texture: tex, J, W };
}

/**
 * Patches `material` to synthesize positions from a basis. Returns the uniforms to drive it:
 * `uBasis` (0: plain positions, 1: basis), `uFields` (texture), `uCoef` (vec3[K+1] as a flat
 * Float32Array of 3*(K+1): [k] = (x, y, z) coefficient of field k), `uK1`, `uJ`, `uW`.
 * @param {import('three').Material} material
 * @param {number} maxK1 the largest K+1 any segment uses (the uniform array size)
 */
export function patchMaterial(material, maxK1) {
  const done = material.userData.meshwaveUniforms;
  if (done && done.uCoef.value.length >= 3 * maxK1) return done;
  const uniforms = {
    uBasis: { value: 0 },
    uFields: { value: null },
    uCoef: { value: new Float32Array(3 * maxK1) },
    uK1: { value: 1 },
    uJ: { value: 1 },
    uW: { value: 1 },
  };
  material.flatShading = true;
  material.onBeforeCompile = (shader) => {
    Object.assign(shader.uniforms, uniforms);
    shader.vertexShader = shader.vertexShader
      .replace('#include <common>', `#include <common>
uniform int uBasis;
uniform highp sampler2D uFields;
uniform vec3 uCoef[${maxK1}];
uniform int uK1;
uniform int uJ;
uniform int uW;
vec3 meshwaveBasis(vec3 mean) {
  int v = gl_VertexID;
  int x = v % uW;
  int y0 = (v / uW) * uJ;
  vec3 p = mean;
  for (int j = 0; j < uJ; j++) {
    vec4 f = texelFetch(uFields, ivec2(x, y0 + j), 0);
    int k = 4 * j;
    p += f.x * uCoef[k];
    if (k + 1 < uK1) p += f.y * uCoef[k + 1];
    if (k + 2 < uK1) p += f.z * uCoef[k + 2];
    if (k + 3 < uK1) p += f.w * uCoef[k + 3];
  }
  return p;
}`)
      .replace('#include <begin_vertex>', `#include <begin_vertex>
if (uBasis == 1) transformed = meshwaveBasis(transformed);`);
  };
  material.customProgramCacheKey = () => `meshwave-basis-${maxK1}`;
  material.needsUpdate = true;
  material.userData.meshwaveUniforms = uniforms;
  return uniforms;
}
