// Reading and writing .npy files (NumPy format 1.0/2.0, little-endian, C order) for the
// testbench: float32 arrays in, float32 or int64 arrays out.
#ifndef TRELLIS_NPY_H
#define TRELLIS_NPY_H

#include <stdint.h>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

namespace npy {

inline void fail(const std::string &what) {
  std::fprintf(stderr, "error: %s\n", what.c_str());
  std::exit(2);
}

// A float32 array and its shape.
struct Array {
  std::vector<size_t> shape;
  std::vector<float> data;
};

inline Array read_f32(const char *path) {
  FILE *f = std::fopen(path, "rb");
  if (!f) fail(std::string("cannot open ") + path);
  unsigned char magic[8];
  if (std::fread(magic, 1, 8, f) != 8 || std::memcmp(magic, "\x93NUMPY", 6) != 0)
    fail(std::string(path) + " is not a .npy file");
  size_t hlen = 0;
  if (magic[6] == 1) {
    unsigned char b[2];
    if (std::fread(b, 1, 2, f) != 2) fail(std::string(path) + ": truncated header");
    hlen = b[0] | (b[1] << 8);
  } else {
    unsigned char b[4];
    if (std::fread(b, 1, 4, f) != 4) fail(std::string(path) + ": truncated header");
    hlen = b[0] | (b[1] << 8) | (b[2] << 16) | ((size_t)b[3] << 24);
  }
  if (hlen > 65536) fail(std::string(path) + ": header too long");
  std::string h(hlen, ' ');
  if (std::fread(&h[0], 1, hlen, f) != hlen) fail(std::string(path) + ": truncated header");
  if (h.find("'<f4'") == std::string::npos)
    fail(std::string(path) + ": the input must be float32 ('<f4'), as trellis run takes it");
  if (h.find("'fortran_order': True") != std::string::npos)
    fail(std::string(path) + ": Fortran order is not supported");
  size_t open = h.find('(', h.find("'shape'"));
  size_t close = h.find(')', open);
  if (open == std::string::npos || close == std::string::npos)
    fail(std::string(path) + ": no shape in the header");
  Array a;
  size_t n = 1;
  std::string dims = h.substr(open + 1, close - open - 1);
  size_t i = 0;
  while (i < dims.size()) {
    while (i < dims.size() && (dims[i] == ' ' || dims[i] == ',')) i++;
    if (i >= dims.size()) break;
    size_t d = 0;
    while (i < dims.size() && dims[i] >= '0' && dims[i] <= '9') d = d * 10 + (dims[i++] - '0');
    a.shape.push_back(d);
    n *= d;
  }
  a.data.resize(n);
  if (std::fread(a.data.data(), 4, n, f) != n) fail(std::string(path) + ": truncated data");
  std::fclose(f);
  return a;
}

inline void write(const char *path, const char *descr, const std::vector<size_t> &shape,
                  const void *data, size_t bytes) {
  std::string h = std::string("{'descr': '") + descr + "', 'fortran_order': False, 'shape': (";
  for (size_t i = 0; i < shape.size(); i++) {
    h += std::to_string(shape[i]);
    if (shape.size() == 1 || i + 1 < shape.size()) h += ",";
    if (i + 1 < shape.size()) h += " ";
  }
  h += "), }";
  while ((10 + h.size() + 1) % 64 != 0) h += ' ';
  h += '\n';
  FILE *f = std::fopen(path, "wb");
  if (!f) fail(std::string("cannot write ") + path);
  const unsigned char head[10] = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0,
                                  (unsigned char)(h.size() & 0xff),
                                  (unsigned char)(h.size() >> 8)};
  std::fwrite(head, 1, 10, f);
  std::fwrite(h.data(), 1, h.size(), f);
  std::fwrite(data, 1, bytes, f);
  std::fclose(f);
}

}  // namespace npy

#endif
