// Per-vertex normals of a triangle mesh (area-weighted face normals, normalised), typed arrays only.

/**
 * Writes the vertex normals of `positions` (V*3 floats, xyz per vertex) for the triangles
 * `indices` (3 per triangle) into `out` (V*3 floats) and returns it.
 * @param {Float32Array} positions
 * @param {Uint32Array} indices
 * @param {Float32Array} out
 * @param {number} [offset] index of the frame's first float in `positions` (default 0)
 * @returns {Float32Array}
 */
export function vertexNormals(positions, indices, out, offset = 0) {
  out.fill(0);
  const p = positions;
  for (let i = 0; i < indices.length; i += 3) {
    const a = indices[i] * 3, b = indices[i + 1] * 3, c = indices[i + 2] * 3;
    const ax = p[offset + a], ay = p[offset + a + 1], az = p[offset + a + 2];
    const ux = p[offset + b] - ax, uy = p[offset + b + 1] - ay, uz = p[offset + b + 2] - az;
    const vx = p[offset + c] - ax, vy = p[offset + c + 1] - ay, vz = p[offset + c + 2] - az;
    const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    out[a] += nx; out[a + 1] += ny; out[a + 2] += nz;
    out[b] += nx; out[b + 1] += ny; out[b + 2] += nz;
    out[c] += nx; out[c + 1] += ny; out[c + 2] += nz;
  }
  for (let i = 0; i < out.length; i += 3) {
    const x = out[i], y = out[i + 1], z = out[i + 2];
    const n = Math.sqrt(x * x + y * y + z * z);
    if (n > 0) { out[i] = x / n; out[i + 1] = y / n; out[i + 2] = z / n; } else { out[i + 2] = 1; }
  }
  return out;
}
