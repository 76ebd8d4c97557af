// avrcl view: the shaders' sources (GLSL ES 3.00), loaded before viewer.js (docs/viewer.md).
//
// EVAL is kernels/evaluate.cl's avr_evaluate and RAY kernels/raycast.cl's avr_raycast, line by
// line where they can be; @NAME@ marks what viewer.js's compile() fills in per store.
"use strict";

const CURVE_MAX = 16;  // opacity curve nodes (avrcl/view/state.py MAX_CURVE_NODES)

const VERT = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

// The SH basis, shared by pass 1 and the tests' check of it (shBasis); needs ORDER, NC and
// tab(row, i) reading the tables texture (row 0 a[l][m], 1 b[l][m], 2 Q_m^m).
const SH_GLSL = `// avrcl/core/sh.py's real orthonormal SH (flat index l*l + l + m), by evaluate.cl's recurrences.
void real_sh(vec3 d, out float Y[NC]) {
  float c = 1.0, s = 0.0;  // c + i s = (x + i y)^m
  for (int m = 0; m <= ORDER; ++m) {
    if (m > 0) { float c2 = d.x * c - d.y * s; s = d.x * s + d.y * c; c = c2; }
    float q2 = tab(2, m), q1 = 0.0;
    for (int l = m; l <= ORDER; ++l) {
      float q;
      if (l == m) {
        q = q2;
      } else if (l == m + 1) {
        q = sqrt(2.0 * float(m) + 3.0) * d.z * q2;
        q1 = q;
      } else {
        int at = l * (ORDER + 1) + m;
        q = tab(0, at) * (d.z * q1 - tab(1, at) * q2);
        q2 = q1;
        q1 = q;
      }
      int base = l * l + l;
      if (m == 0) { Y[base] = q; }
      else { Y[base + m] = 1.41421356237 * q * c; Y[base - m] = 1.41421356237 * q * s; }
    }
  }
}`;

// Pass 1: evaluate.cl's avr_evaluate, one fragment per voxel of layer k (padded frame).
const EVAL = `#version 300 es
precision highp float; precision highp int; precision highp sampler2D;
#define NT @NT@
#define NCH @NCH@
#define ORDER @ORDER@
#define NC ((ORDER + 1) * (ORDER + 1))
#define NG @NG@
#define NLM @NLM@
uniform sampler2D coef;     // RGBA32F, tw texels a row: texel g*nvox + v (avrcl/view/encoding.py)
uniform sampler2D tables;   // R32F (NC, 4): a[l][m], b[l][m], Q_m^m, the region's SH indices
uniform int tw, nvox, layer, block_size, ortho, per_voxel, n_curve;
uniform ivec3 dims, lo;
uniform vec3 grid_lo, origin, eye, fwd;
uniform float h, tau_scale, area_floor, step_ratio;
uniform float type_scale[NT];
uniform vec3 type_tint[NT];
uniform vec2 curve[${CURVE_MAX}];
out vec4 outc;

vec4 fetch(int n) { return texelFetch(coef, ivec2(n % tw, n / tw), 0); }
float tab(int row, int i) { return texelFetch(tables, ivec2(i, row), 0).r; }
float expm1_(float x) { return abs(x) < 1e-3 ? x * (1.0 + x * (0.5 + x / 6.0)) : exp(x) - 1.0; }
float log1p_(float x) { return abs(x) < 1e-3 ? x * (1.0 - x * (0.5 - x / 3.0)) : log(1.0 + x); }

${SH_GLSL}
float curve_eval(float x) {
  if (x <= curve[0].x) return curve[0].y;
  for (int i = 1; i < n_curve; ++i) {
    vec2 a = curve[i - 1], b = curve[i];
    if (x <= b.x) return (b.x > a.x) ? a.y + (b.y - a.y) * (x - a.x) / (b.x - a.x) : b.y;
  }
  return curve[n_curve - 1].y;
}

void main() {
  int i = int(gl_FragCoord.x) - 1, j = int(gl_FragCoord.y) - 1, k = layer;
  if (i < 0 || j < 0 || i >= dims.x || j >= dims.y) { outc = vec4(0.0); return; }
  int v = i + dims.x * (j + dims.y * k);
  if (fetch(v).x == 0.0) { outc = vec4(0.0); return; }  // not an entry: stays empty
  vec3 V;
  if (ortho == 1) {
    V = -fwd;
  } else if (per_voxel == 1) {
    V = normalize(eye - (origin + (vec3(ivec3(i, j, k)) + 0.5) * h));
  } else {  // the block's centre (Grid.block_bounds, the whole block)
    ivec3 b = (lo + ivec3(i, j, k)) / block_size;
    V = normalize(eye - (grid_lo + (vec3(b) + 0.5) * (float(block_size) * h)));
  }
  float Y[NC];
  real_sh(V, Y);
  vec4 Yg[NG];
  for (int g = 0; g < NG; ++g) {
    for (int q = 0; q < 4; ++q) {
      int at = 4 * g + q;
      Yg[g][q] = at < NLM ? Y[int(tab(3, at))] : 0.0;
    }
  }
  float area = 0.0, tau = 0.0;
  vec3 ca = vec3(0.0);
  for (int t = 0; t < NT; ++t) {
    float st = type_scale[t];
    if (st == 0.0) continue;
    float ch[NCH];
    for (int c = 0; c < NCH; ++c) {
      float sum = 0.0;
      int g0 = (1 + (t * NCH + c) * NG) * nvox + v;
      for (int g = 0; g < NG; ++g) sum += dot(fetch(g0 + g * nvox), Yg[g]);
      ch[c] = sum;
    }
    area += st * ch[0];
#if NCH == 5
    ca += st * type_tint[t] * vec3(ch[1], ch[2], ch[3]);
#else
    ca += st * type_tint[t] * ch[1];
#endif
    tau += st * ch[NCH - 1];
  }
  vec3 colour = area > area_floor ? max(ca / area, vec3(0.0)) : vec3(0.0);
  float alpha = -expm1_(-tau_scale * max(tau, 0.0));
  alpha = clamp(curve_eval(alpha), 0.0, 1.0);
  alpha = alpha < 1.0 ? -expm1_(step_ratio * log1p_(-alpha)) : 1.0;
  outc = vec4(colour * alpha, alpha);
}`;

// Pass 2: raycast.cl's avr_raycast (without its empty-space skipping, which changes nothing).
const RAY = `#version 300 es
precision highp float; precision highp int; precision highp sampler3D;
uniform sampler3D vol;  // padded region volume, premultiplied RGBA, step-corrected
uniform ivec3 dims;
uniform vec3 origin, eye, pix_right, pix_up, fwd;
uniform float h, stp, alpha_stop;
uniform int ortho;
uniform vec2 size;
uniform vec4 bg;        // premultiplied background
out vec4 outc;

vec4 sample_volume(vec3 p) {
  vec3 q = p + 0.5;  // p - 1/2 in padded coordinates (+1)
  vec3 f0 = clamp(floor(q), vec3(0.0), vec3(dims));
  vec3 f = clamp(q - f0, 0.0, 1.0);
  ivec3 a = ivec3(f0), b = a + 1;
  vec4 c00 = mix(texelFetch(vol, ivec3(a.x, a.y, a.z), 0), texelFetch(vol, ivec3(b.x, a.y, a.z), 0), f.x);
  vec4 c10 = mix(texelFetch(vol, ivec3(a.x, b.y, a.z), 0), texelFetch(vol, ivec3(b.x, b.y, a.z), 0), f.x);
  vec4 c01 = mix(texelFetch(vol, ivec3(a.x, a.y, b.z), 0), texelFetch(vol, ivec3(b.x, a.y, b.z), 0), f.x);
  vec4 c11 = mix(texelFetch(vol, ivec3(a.x, b.y, b.z), 0), texelFetch(vol, ivec3(b.x, b.y, b.z), 0), f.x);
  return mix(mix(c00, c10, f.y), mix(c01, c11, f.y), f.z);
}

vec3 srgb(vec3 x) {
  x = clamp(x, 0.0, 1.0);
  return mix(1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, 12.92 * x, vec3(lessThanEqual(x, vec3(0.0031308))));
}

void main() {
  // gl_FragCoord is (col + 1/2, height - row - 1/2): u, v as in raycast.cl
  float u = gl_FragCoord.x - 0.5 * size.x, v = gl_FragCoord.y - 0.5 * size.y;
  vec3 ow, dw;
  if (ortho == 1) { ow = eye + u * pix_right + v * pix_up; dw = fwd; }
  else { ow = eye; dw = normalize(fwd + u * pix_right + v * pix_up); }
  vec3 o = (ow - origin) / h, d = dw;
  const float tiny = 1e-30;
  vec3 dsafe = vec3(abs(d.x) > tiny ? d.x : tiny, abs(d.y) > tiny ? d.y : tiny, abs(d.z) > tiny ? d.z : tiny);
  vec3 inv = 1.0 / dsafe;
  vec3 ta = (vec3(-0.5) - o) * inv, tb = (vec3(dims) + 0.5 - o) * inv;
  vec3 tmin = min(ta, tb), tmax = max(ta, tb);
  float t_near = max(max(max(tmin.x, tmin.y), tmin.z), 0.0), t_far = min(min(tmax.x, tmax.y), tmax.z);
  vec4 acc = vec4(0.0);
  if (t_far > t_near) {
    for (int k = 0; k < 1000000; ++k) {
      float t = t_near + (float(k) + 0.5) * stp;
      if (t > t_far) break;
      vec4 s = sample_volume(o + t * d);
      if (s.w > 0.0) {
        acc += (1.0 - acc.w) * s;
        if (acc.w > alpha_stop) break;
      }
    }
  }
  vec4 c = acc + (1.0 - acc.w) * bg;
  float a = clamp(c.w, 0.0, 1.0);
  outc = vec4(a > 0.0 ? srgb(c.rgb / a) : vec3(0.0), a);  // straight alpha, as to_srgb8
}`;

// The tests' check of the SH basis: Y[i] at direction n for fragment (i, n).
const SHTEST = `#version 300 es
precision highp float; precision highp int; precision highp sampler2D;
#define ORDER @ORDER@
#define NC ((ORDER + 1) * (ORDER + 1))
uniform sampler2D tables, dirs;
out vec4 outc;
float tab(int row, int i) { return texelFetch(tables, ivec2(i, row), 0).r; }
${SH_GLSL}
void main() {
  int i = int(gl_FragCoord.x), n = int(gl_FragCoord.y);
  float Y[NC];
  real_sh(normalize(texelFetch(dirs, ivec2(n, 0), 0).xyz), Y);
  outc = vec4(Y[i], 0.0, 0.0, 1.0);
}`;
