// A C-simulation model of Vitis HLS' hls::stream (a FIFO of unbounded depth), for
// compiling the accelerator with g++ (csim.sh puts this folder first on the include
// path; Vitis HLS uses its own hls_stream.h).
#ifndef TRELLIS_HLS_STREAM_H
#define TRELLIS_HLS_STREAM_H

#include <cstdio>
#include <cstdlib>
#include <deque>
#include <string>

namespace hls {

template <typename T>
class stream {
 public:
  stream() {}
  explicit stream(const char *name) : name_(name) {}
  void write(const T &v) { q_.push_back(v); }
  T read() {
    if (q_.empty()) {
      std::fprintf(stderr, "error: read from the empty stream %s\n", name_.c_str());
      std::exit(1);
    }
    T v = q_.front();
    q_.pop_front();
    return v;
  }
  bool empty() const { return q_.empty(); }
  size_t size() const { return q_.size(); }

 private:
  std::deque<T> q_;
  std::string name_;
};

}  // namespace hls

#endif
