// Trellis' streaming kernels for a FINN-style dataflow accelerator (header only, C++14,
// written for Vitis HLS; C-simulated with g++ against the open ap_int.h headers).
//
// Every kernel reads and writes hls::stream words of packed lanes: lane i of a word holds
// bits [(i+1)*B-1 : i*B] (lane 0 in the least significant bits), as FINN packs them. One
// call processes one frame. Streams between kernels carry the network's NHWC order:
// pixel by pixel, channels fastest; a sliding window emits each output pixel's receptive
// field (kernel row, kernel column, channel) for a matrix unit, or channel folds outermost
// (fold, kernel row, kernel column) for a depthwise unit or a pool.
//
// Element types are template parameters as (bits, signed) pairs; accumulators and
// thresholds are ap_int of the widths the generator computed from the exact integer
// ranges of the network, so nothing wraps.
#ifndef TRELLIS_FINN_KERNELS_H
#define TRELLIS_FINN_KERNELS_H

#ifndef AP_INT_MAX_W
#define AP_INT_MAX_W 8191
#endif
#include <ap_int.h>
#include <hls_stream.h>
#include <stdint.h>
#include <string.h>

namespace trellis {

// The value of lane `i` of `word`, B bits, signed or not, widened to ap_int<B + 1>.
template <unsigned B, bool S, int N>
inline ap_int<B + 1> lane(const ap_uint<N> &word, unsigned i) {
#pragma HLS INLINE
  ap_uint<B> bits = word((i + 1) * B - 1, i * B);
  ap_int<B + 1> v;
  if (S) {
    ap_int<B> s;
    s(B - 1, 0) = bits;
    v = s;
  } else {
    v = bits;
  }
  return v;
}

// Writes the low B bits of `value` into lane `i` of `word`.
template <unsigned B, int N, typename T>
inline void set_lane(ap_uint<N> &word, unsigned i, const T &value) {
#pragma HLS INLINE
  ap_int<B> v = value;
  word((i + 1) * B - 1, i * B) = v(B - 1, 0);
}

// The float of a 32-bit lane.
template <int N>
inline float float_lane(const ap_uint<N> &word, unsigned i) {
#pragma HLS INLINE
  const ap_uint<32> lane_bits = word((i + 1) * 32 - 1, i * 32);
  const uint32_t bits = (uint32_t)lane_bits.to_uint();
  float f;
  memcpy(&f, &bits, 4);
  return f;
}

// Lane `i` (B bits from bit i*B) of a word held as 64-bit limbs, least significant limb
// first, as a signed or unsigned integer. Plain 64-bit shifts, so C simulation is fast and
// synthesis sees constant shifts once loops are unrolled.
template <unsigned B, bool S>
inline long long limb_lane(const uint64_t *limbs, unsigned i) {
#pragma HLS INLINE
  const unsigned bit = i * B, l = bit / 64, o = bit % 64;
  uint64_t v = limbs[l] >> o;
  if (o + B > 64) v |= limbs[l + 1] << (64 - o);
  const uint64_t mask = B >= 64 ? ~0ull : ((1ull << B) - 1);
  v &= mask;
  if (S && B < 64 && ((v >> (B - 1)) & 1)) return (long long)(v | ~mask);
  return (long long)v;
}

// Ones in a 64-bit limb.
inline unsigned ones(uint64_t v) {
#pragma HLS INLINE
#ifdef __SYNTHESIS__
  unsigned n = 0;
  for (unsigned b = 0; b < 64; b++) {
#pragma HLS UNROLL
    n += (v >> b) & 1;
  }
  return n;
#else
  return (unsigned)__builtin_popcountll(v);
#endif
}

// A word's bits as 64-bit limbs, least significant first.
template <int N>
inline void to_limbs(const ap_uint<N> &w, uint64_t limbs[(N + 63) / 64]) {
#pragma HLS INLINE
  for (int l = 0; l < (N + 63) / 64; l++) {
#pragma HLS UNROLL
    const int hi = (l + 1) * 64 - 1 < N - 1 ? (l + 1) * 64 - 1 : N - 1;
    const ap_uint<64> limb = w(hi, l * 64);
    limbs[l] = (uint64_t)limb.to_uint64();
  }
}

// The output word of PE accumulators for fold `nf`: each accumulator itself (NT = 0), or
// act_val + #{t <= acc} over its thresholds thresholds[pe][nf][0..NT).
template <unsigned PE, unsigned O, unsigned NT, unsigned TB, unsigned NF, int ACC>
inline ap_uint<PE * O> activate(const ap_int<ACC> acc[PE],
                                const int64_t thresholds[PE][NF][NT > 0 ? NT : 1],
                                unsigned nf, int act_val) {
#pragma HLS INLINE
  ap_uint<PE * O> word = 0;
  for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
    if (NT == 0) {
      set_lane<O>(word, pe, acc[pe]);
    } else {
      int count = act_val;
      for (unsigned t = 0; t < NT; t++) {
#pragma HLS UNROLL
        count += (ap_int<TB>(thresholds[pe][nf][t]) <= acc[pe]) ? 1 : 0;
      }
      set_lane<O>(word, pe, count);
    }
  }
  return word;
}

// Matrix x vector with optional thresholds (FINN's MVAU): for each of `vectors` input
// vectors of MW elements (MW/SIMD words of SIMD lanes), MH outputs (MH/PE words of PE
// lanes). Weights: weights[pe][nf * (MW/SIMD) + sf] holds row nf*PE+pe, columns
// sf*SIMD .. sf*SIMD+SIMD-1 (lane = column offset), as 64-bit limbs of the SIMD*W-bit word.
// XNOR: inputs and weights are bits that stand for +-1 and the product counts agreements.
// NT = 0: the accumulator is the output; else out = act_val + #{t <= acc} over
// thresholds[pe][nf][0..NT). The SIMD products of one word are summed first (in ACC bits
// for synthesis, in a 64-bit integer for C simulation: ACC holds every partial sum, so
// both give the same integers), then added to the PE's accumulator.
template <unsigned MW, unsigned MH, unsigned SIMD, unsigned PE, unsigned A, bool AS,
          unsigned W, bool WS, unsigned O, unsigned ACC, bool XNOR, unsigned NT,
          unsigned TB>
void mvau(hls::stream<ap_uint<SIMD * A> > &in, hls::stream<ap_uint<PE * O> > &out,
          const uint64_t weights[PE][(MH / PE) * (MW / SIMD)][(SIMD * W + 63) / 64],
          const int64_t thresholds[PE][MH / PE][NT > 0 ? NT : 1], int act_val,
          unsigned vectors) {
#ifdef __SYNTHESIS__
  typedef ap_int<ACC> partial_t;
#else
  typedef long long partial_t;
#endif
  const unsigned SF = MW / SIMD, NF = MH / PE, XL = (SIMD * A + 63) / 64;
  uint64_t buf[MW / SIMD][(SIMD * A + 63) / 64];
  for (unsigned v = 0; v < vectors; v++) {
    for (unsigned sf = 0; sf < SF; sf++) {
#pragma HLS PIPELINE II = 1
      to_limbs<SIMD * A>(in.read(), buf[sf]);
    }
    for (unsigned nf = 0; nf < NF; nf++) {
      ap_int<ACC> acc[PE];
#pragma HLS ARRAY_PARTITION variable = acc complete
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        acc[pe] = 0;
      }
      for (unsigned sf = 0; sf < SF; sf++) {
#pragma HLS PIPELINE II = 1
        const uint64_t *x = buf[sf];
        for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
          const uint64_t *w = weights[pe][nf * SF + sf];
          partial_t p = 0;
          if (XNOR) {
            for (unsigned l = 0; l < XL; l++) {
#pragma HLS UNROLL
              const unsigned bits = SIMD - l * 64 < 64 ? SIMD - l * 64 : 64;
              const uint64_t mask = bits >= 64 ? ~0ull : ((1ull << bits) - 1);
              p += ones(~(x[l] ^ w[l]) & mask);
            }
          } else {
            for (unsigned s = 0; s < SIMD; s++) {
#pragma HLS UNROLL
              p += limb_lane<A, AS>(x, s) * limb_lane<W, WS>(w, s);
            }
          }
          acc[pe] += p;
        }
      }
      out.write(activate<PE, O, NT, TB, MH / PE>(acc, thresholds, nf, act_val));
    }
  }
}

// Depthwise kernels (FINN's VVAU, SIMD = 1): for each of `pixels` output pixels and each
// channel fold cf, K words of PE lanes (one kernel tap each, channel cf*PE+lane); weights
// weights[pe][cf * K + k] is tap k of channel cf*PE+pe (one W-bit lane, W <= 64).
template <unsigned C, unsigned K, unsigned PE, unsigned A, bool AS, unsigned W, bool WS,
          unsigned O, unsigned ACC, unsigned NT, unsigned TB>
void vvau(hls::stream<ap_uint<PE * A> > &in, hls::stream<ap_uint<PE * O> > &out,
          const uint64_t weights[PE][(C / PE) * K],
          const int64_t thresholds[PE][C / PE][NT > 0 ? NT : 1], int act_val,
          unsigned pixels) {
  const unsigned CF = C / PE;
  for (unsigned p = 0; p < pixels; p++) {
    for (unsigned cf = 0; cf < CF; cf++) {
      ap_int<ACC> acc[PE];
#pragma HLS ARRAY_PARTITION variable = acc complete
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        acc[pe] = 0;
      }
      for (unsigned k = 0; k < K; k++) {
#pragma HLS PIPELINE II = 1
        uint64_t x[(PE * A + 63) / 64];
        to_limbs<PE * A>(in.read(), x);
        for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
          acc[pe] += limb_lane<A, AS>(x, pe) * limb_lane<W, WS>(&weights[pe][cf * K + k], 0);
        }
      }
      out.write(activate<PE, O, NT, TB, C / PE>(acc, thresholds, cf, act_val));
    }
  }
}

// Standalone thresholds on an integer stream (FINN's Thresholding): `vectors` pixels of C
// channels in C/PE words of PE lanes.
template <unsigned C, unsigned PE, unsigned A, bool AS, unsigned O, unsigned NT, unsigned TB>
void thresholding(hls::stream<ap_uint<PE * A> > &in, hls::stream<ap_uint<PE * O> > &out,
                  const int64_t thresholds[PE][C / PE][NT], int act_val, unsigned vectors) {
  for (unsigned v = 0; v < vectors; v++) {
    for (unsigned cf = 0; cf < C / PE; cf++) {
#pragma HLS PIPELINE II = 1
      const ap_uint<PE * A> x = in.read();
      ap_uint<PE * O> word = 0;
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        int count = act_val;
        const ap_int<A + 1> a = lane<A, AS>(x, pe);
        for (unsigned t = 0; t < NT; t++) {
#pragma HLS UNROLL
          count += (ap_int<TB>(thresholds[pe][cf][t]) <= a) ? 1 : 0;
        }
        set_lane<O>(word, pe, count);
      }
      out.write(word);
    }
  }
}

// Thresholds on the float input (the network's input quantiser): lanes are float32 bit
// patterns, thresholds too (compared as floats, as the interpreter does).
template <unsigned C, unsigned PE, unsigned O, unsigned NT>
void thresholding_float(hls::stream<ap_uint<PE * 32> > &in,
                        hls::stream<ap_uint<PE * O> > &out,
                        const uint32_t thresholds[PE][C / PE][NT], int act_val,
                        unsigned vectors) {
  for (unsigned v = 0; v < vectors; v++) {
    for (unsigned cf = 0; cf < C / PE; cf++) {
#pragma HLS PIPELINE II = 1
      const ap_uint<PE * 32> x = in.read();
      ap_uint<PE * O> word = 0;
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        const float a = float_lane(x, pe);
        int count = act_val;
        for (unsigned t = 0; t < NT; t++) {
#pragma HLS UNROLL
          float th;
          uint32_t bits = thresholds[pe][cf][t];
          memcpy(&th, &bits, 4);
          count += (th <= a) ? 1 : 0;
        }
        set_lane<O>(word, pe, count);
      }
      out.write(word);
    }
  }
}

// Zero padding of an IH x IW map of C channels (C/SIMD words per pixel).
template <unsigned IH, unsigned IW, unsigned C, unsigned SIMD, unsigned B, unsigned PT,
          unsigned PL, unsigned PB, unsigned PR>
void fmpadding(hls::stream<ap_uint<SIMD * B> > &in, hls::stream<ap_uint<SIMD * B> > &out) {
  for (unsigned h = 0; h < IH + PT + PB; h++) {
    for (unsigned w = 0; w < IW + PL + PR; w++) {
      for (unsigned cf = 0; cf < C / SIMD; cf++) {
#pragma HLS PIPELINE II = 1
        const bool inside = h >= PT && h < PT + IH && w >= PL && w < PL + IW;
        out.write(inside ? in.read() : ap_uint<SIMD * B>(0));
      }
    }
  }
}

// The sliding window of an IH x IW map of C channels (C/SIMD words per pixel), for an
// OH x OW output with a KH x KW kernel, strides SH, SW and dilations DH, DW. The frame is
// buffered whole (FINN's RTL generator keeps only the lines a window spans; its cost is
// what the estimates give).
template <unsigned IH, unsigned IW, unsigned C, unsigned SIMD, unsigned B, unsigned OH,
          unsigned OW, unsigned KH, unsigned KW, unsigned SH, unsigned SW, unsigned DH,
          unsigned DW, bool DEPTHWISE>
void swg(hls::stream<ap_uint<SIMD * B> > &in, hls::stream<ap_uint<SIMD * B> > &out) {
  const unsigned CF = C / SIMD;
  ap_uint<SIMD * B> buf[IH * IW * CF];
  for (unsigned i = 0; i < IH * IW * CF; i++) {
#pragma HLS PIPELINE II = 1
    buf[i] = in.read();
  }
  for (unsigned oh = 0; oh < OH; oh++) {
    for (unsigned ow = 0; ow < OW; ow++) {
      if (DEPTHWISE) {
        for (unsigned cf = 0; cf < CF; cf++) {
          for (unsigned kh = 0; kh < KH; kh++) {
            for (unsigned kw = 0; kw < KW; kw++) {
#pragma HLS PIPELINE II = 1
              const unsigned h = oh * SH + kh * DH, w = ow * SW + kw * DW;
              out.write(buf[(h * IW + w) * CF + cf]);
            }
          }
        }
      } else {
        for (unsigned kh = 0; kh < KH; kh++) {
          for (unsigned kw = 0; kw < KW; kw++) {
            for (unsigned cf = 0; cf < CF; cf++) {
#pragma HLS PIPELINE II = 1
              const unsigned h = oh * SH + kh * DH, w = ow * SW + kw * DW;
              out.write(buf[(h * IW + w) * CF + cf]);
            }
          }
        }
      }
    }
  }
}

// Max pooling of the windows a depthwise sliding window gives: for each of `pixels`
// output pixels and channel fold, K words of PE lanes, their lane-wise maximum.
template <unsigned C, unsigned PE, unsigned K, unsigned B, bool S>
void maxpool(hls::stream<ap_uint<PE * B> > &in, hls::stream<ap_uint<PE * B> > &out,
             unsigned pixels) {
  for (unsigned p = 0; p < pixels; p++) {
    for (unsigned cf = 0; cf < C / PE; cf++) {
      ap_int<B + 1> best[PE];
#pragma HLS ARRAY_PARTITION variable = best complete
      for (unsigned k = 0; k < K; k++) {
#pragma HLS PIPELINE II = 1
        const ap_uint<PE * B> x = in.read();
        for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
          const ap_int<B + 1> v = lane<B, S>(x, pe);
          if (k == 0 || v > best[pe]) best[pe] = v;
        }
      }
      ap_uint<PE * B> word = 0;
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        set_lane<B>(word, pe, best[pe]);
      }
      out.write(word);
    }
  }
}

// Each channel's sum over `pixels` pixels of C channels (C/PE words of PE lanes per
// pixel), written as C/PE words of PE lanes of O bits once the frame is read (FINN's
// GlobalAccPool; the accumulator holds the exact sum's range).
template <unsigned C, unsigned PE, unsigned B, bool S, unsigned O, unsigned ACC>
void global_acc_pool(hls::stream<ap_uint<PE * B> > &in, hls::stream<ap_uint<PE * O> > &out,
                     unsigned pixels) {
  ap_int<ACC> acc[C];
#pragma HLS ARRAY_PARTITION variable = acc cyclic factor = PE
  for (unsigned c = 0; c < C; c++) acc[c] = 0;
  for (unsigned p = 0; p < pixels; p++) {
    for (unsigned cf = 0; cf < C / PE; cf++) {
#pragma HLS PIPELINE II = 1
      const ap_uint<PE * B> x = in.read();
      for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
        acc[cf * PE + pe] += lane<B, S>(x, pe);
      }
    }
  }
  for (unsigned cf = 0; cf < C / PE; cf++) {
#pragma HLS PIPELINE II = 1
    ap_uint<PE * O> word = 0;
    for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
      set_lane<O>(word, pe, acc[cf * PE + pe]);
    }
    out.write(word);
  }
}

// The index of the largest of L values (L/PE words of PE lanes); the first of equals.
template <unsigned L, unsigned PE, unsigned B, bool S, unsigned O>
void label_select(hls::stream<ap_uint<PE * B> > &in, hls::stream<ap_uint<O> > &out) {
  ap_int<B + 1> best = 0;
  unsigned index = 0;
  for (unsigned f = 0; f < L / PE; f++) {
#pragma HLS PIPELINE II = 1
    const ap_uint<PE * B> x = in.read();
    for (unsigned pe = 0; pe < PE; pe++) {
      const ap_int<B + 1> v = lane<B, S>(x, pe);
      const unsigned i = f * PE + pe;
      if (i == 0 || v > best) {
        best = v;
        index = i;
      }
    }
  }
  out.write(ap_uint<O>(index));
}

// A residual block's fork: every word of the input written to each of N streams (FINN's
// DuplicateStreams); `words` words per frame.
template <unsigned N, unsigned W>
void duplicate_streams(hls::stream<ap_uint<W> > &in, hls::stream<ap_uint<W> > out[N],
                       unsigned words) {
  for (unsigned i = 0; i < words; i++) {
#pragma HLS PIPELINE II = 1
    const ap_uint<W> x = in.read();
    for (unsigned k = 0; k < N; k++) {
#pragma HLS UNROLL
      out[k].write(x);
    }
  }
}

// A residual join: the lane-wise sum of two integer streams of PE lanes (FINN's
// ElementwiseAdd), A and B bits in, O bits out (wide enough for every sum); `words` words
// per frame.
template <unsigned PE, unsigned A, bool AS, unsigned B, bool BS, unsigned O>
void add_streams(hls::stream<ap_uint<PE * A> > &lhs, hls::stream<ap_uint<PE * B> > &rhs,
                 hls::stream<ap_uint<PE * O> > &out, unsigned words) {
  for (unsigned i = 0; i < words; i++) {
#pragma HLS PIPELINE II = 1
    const ap_uint<PE * A> x = lhs.read();
    const ap_uint<PE * B> y = rhs.read();
    ap_uint<PE * O> word = 0;
    for (unsigned pe = 0; pe < PE; pe++) {
#pragma HLS UNROLL
      const ap_int<O + 1> sum = ap_int<O + 1>(lane<A, AS>(x, pe)) + ap_int<O + 1>(lane<B, BS>(y, pe));
      set_lane<O>(word, pe, sum);
    }
    out.write(word);
  }
}

// A data-width converter: `words` words of IN bits re-cut into words of OUT bits, the bits
// in order (lane order is kept: both sides pack lanes from the least significant bit).
template <unsigned IN, unsigned OUT>
void dwc(hls::stream<ap_uint<IN> > &in, hls::stream<ap_uint<OUT> > &out, unsigned words) {
  ap_uint<IN + OUT> buf = 0;
  unsigned have = 0;
  for (unsigned i = 0; i < words; i++) {
    const ap_uint<IN + OUT> w = in.read();
    buf |= w << have;
    have += IN;
    while (have >= OUT) {
      out.write(ap_uint<OUT>(buf(OUT - 1, 0)));
      buf >>= OUT;
      have -= OUT;
    }
  }
}

}  // namespace trellis

#endif
