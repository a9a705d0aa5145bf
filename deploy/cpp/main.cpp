// leader_policy — run the exported leader policy (leader.ts) without Python.
//
//   leader_policy MODEL.ts [--threads T]            CSV observations on stdin -> CSV gains on stdout
//   leader_policy MODEL.ts --bench N [--threads T]  time N batch-1 calls, print one JSON line
//   leader_policy MODEL.ts --metadata               print the embedded metadata JSON
//   --layout-hash HEX   refuse (exit 3) a model trained for another observation layout: HEX is
//                       the running observation builder's table hash (LAYOUTS[v].hash)
//
// Each stdin line is one observation: D comma-separated numbers (D = the layout width,
// 21 for the paper's s_t); empty lines and lines starting with '#' are skipped. Each output
// line is "k_att,k_rep,cos_theta,sin_theta" (physical units, %.9g = float32 round trip),
// one per input line, flushed at once — the batch-1 loop a flight computer would run.
// Errors: one line on stderr, exit status 2 (bad usage/input) or 3 (model not loadable).
#include <ATen/Parallel.h>
#include <torch/script.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <sstream>
#include <string>
#include <unordered_map>
#include <vector>

namespace {

constexpr const char* kMetaKey = "metadata.json";

[[noreturn]] void fail(int status, const std::string& msg) {
  std::fprintf(stderr, "leader_policy: error: %s\n", msg.c_str());
  std::exit(status);
}

// The integer after "key": in a flat JSON object written by deploy/export.py (no JSON
// library on the target; the key is unique in that file).
long json_int(const std::string& json, const std::string& key) {
  const std::string needle = "\"" + key + "\":";
  const auto at = json.find(needle);
  if (at == std::string::npos) return -1;
  return std::strtol(json.c_str() + at + needle.size(), nullptr, 10);
}

// The string after "key": "..." in the same flat JSON ("" when absent; no escapes expected).
std::string json_str(const std::string& json, const std::string& key) {
  const std::string needle = "\"" + key + "\": \"";
  const auto at = json.find(needle);
  if (at == std::string::npos) return "";
  const auto start = at + needle.size();
  const auto end = json.find('"', start);
  return end == std::string::npos ? "" : json.substr(start, end - start);
}

// Parse one CSV line into exactly `dim` floats; false on anything else.
bool parse_row(const std::string& line, long dim, std::vector<float>& out) {
  out.clear();
  const char* p = line.c_str();
  while (true) {
    char* end = nullptr;
    const float v = std::strtof(p, &end);
    if (end == p) return false;
    out.push_back(v);
    while (*end == ' ' || *end == '\t' || *end == '\r') ++end;
    if (*end == '\0') break;
    if (*end != ',') return false;
    p = end + 1;
  }
  return static_cast<long>(out.size()) == dim;
}

double percentile(std::vector<double> v, double q) {
  std::sort(v.begin(), v.end());
  const auto i = static_cast<size_t>(q * static_cast<double>(v.size() - 1) + 0.5);
  return v[std::min(i, v.size() - 1)];
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) fail(2, "usage: leader_policy MODEL.ts [--bench N] [--threads T] [--layout-hash HEX] [--metadata]");
  const std::string model_path = argv[1];
  long bench_n = 0;
  int threads = 1;
  bool show_meta = false;
  std::string want_hash;
  for (int i = 2; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--bench" && i + 1 < argc) {
      bench_n = std::strtol(argv[++i], nullptr, 10);
      if (bench_n <= 0) fail(2, "--bench needs a positive count");
    } else if (a == "--threads" && i + 1 < argc) {
      threads = static_cast<int>(std::strtol(argv[++i], nullptr, 10));
      if (threads <= 0) fail(2, "--threads needs a positive count");
    } else if (a == "--layout-hash" && i + 1 < argc) {
      want_hash = argv[++i];
    } else if (a == "--metadata") {
      show_meta = true;
    } else {
      fail(2, "unknown argument " + a);
    }
  }
  at::set_num_threads(threads);
  at::set_num_interop_threads(1);

  torch::jit::ExtraFilesMap extra{{kMetaKey, ""}};
  torch::jit::Module module;
  const auto t0 = std::chrono::steady_clock::now();
  try {
    module = torch::jit::load(model_path, torch::kCPU, extra);
  } catch (const std::exception& e) {
    std::string what = e.what();
    what = what.substr(0, what.find('\n'));
    fail(3, model_path + ": not a readable TorchScript artefact (" + what.substr(0, 160) + ")");
  }
  module.eval();
  const double load_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  const std::string meta = extra[kMetaKey];
  if (show_meta) {
    std::cout << meta << std::endl;
    return 0;
  }
  const long dim = json_int(meta, "obs_dim");
  if (dim <= 0) fail(3, model_path + ": carries no uavbridge metadata (obs_dim)");
  if (!want_hash.empty()) {
    const std::string have = json_str(meta, "obs_layout_hash");
    if (have != want_hash) {
      fail(3, model_path + ": observation layout " + json_str(meta, "obs_layout_version") + " hash " +
                  have.substr(0, 12) + " differs from the expected " + want_hash.substr(0, 12) + "; refusing to fly it");
    }
  }

  c10::InferenceMode guard;
  std::vector<float> row(static_cast<size_t>(dim), 0.0f);
  auto run = [&](std::vector<float>& obs) {
    std::vector<torch::jit::IValue> in{torch::from_blob(obs.data(), {1, dim}, torch::kFloat32)};
    return module.forward(in).toTensor();
  };

  if (bench_n > 0) {
    for (long i = 0; i < dim; ++i) row[static_cast<size_t>(i)] = 0.01f * static_cast<float>(i);
    for (int i = 0; i < 200; ++i) run(row);  // warm-up (first calls run the profiling executor)
    std::vector<double> us(static_cast<size_t>(bench_n));
    for (long i = 0; i < bench_n; ++i) {
      row[0] = 0.001f * static_cast<float>(i % 100);
      const auto a = std::chrono::steady_clock::now();
      const auto out = run(row);
      const auto b = std::chrono::steady_clock::now();
      if (out.size(1) != 4) fail(3, "model output is not [B, 4]");
      us[static_cast<size_t>(i)] = std::chrono::duration<double, std::micro>(b - a).count();
    }
    std::printf("{\"n\": %ld, \"threads\": %d, \"load_ms\": %.3f, \"median_us\": %.3f, \"p99_us\": %.3f}\n",
                bench_n, threads, load_ms, percentile(us, 0.5), percentile(us, 0.99));
    return 0;
  }

  std::string line;
  long lineno = 0;
  std::vector<float> obs;
  obs.reserve(static_cast<size_t>(dim));
  while (std::getline(std::cin, line)) {
    ++lineno;
    if (line.empty() || line[0] == '#' || line == "\r") continue;
    if (!parse_row(line, dim, obs)) {
      fail(2, "stdin line " + std::to_string(lineno) + ": expected " + std::to_string(dim) + " comma-separated numbers");
    }
    at::Tensor g;
    try {
      g = run(obs);
    } catch (const std::exception& e) {
      std::string what = e.what();
      fail(3, "inference failed: " + what.substr(0, what.find('\n')));
    }
    const float* v = g.data_ptr<float>();
    std::printf("%.9g,%.9g,%.9g,%.9g\n", v[0], v[1], v[2], v[3]);
    std::fflush(stdout);
  }
  return 0;
}
