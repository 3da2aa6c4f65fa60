// A C interface to c10d's TCPStore and ProcessGroupGloo, as libtorch_cpu
// ships them, for the Rust crate vadf-dist. Tensors cross as `at::Tensor*`,
// which is what tch's `Tensor::as_ptr` holds. Every function catches every
// C++ exception and returns it as a malloc'd message (freed by
// vadf_dist_free_error); none lets one unwind into Rust.
#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <vector>

struct vadf_pg {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::ProcessGroupGloo> pg;
  int world;
};

namespace {

char* copy_message(const char* what) {
  size_t n = std::strlen(what);
  char* s = static_cast<char*>(std::malloc(n + 1));
  if (s != nullptr) {
    std::memcpy(s, what, n + 1);
  }
  return s;
}

// Runs `f`, turning any exception into `*err` and a non-zero return.
template <typename F>
int guarded(char** err, F&& f) {
  try {
    f();
    return 0;
  } catch (const c10::Error& e) {
    *err = copy_message(e.what_without_backtrace());
  } catch (const std::exception& e) {
    *err = copy_message(e.what());
  } catch (...) {
    *err = copy_message("unknown C++ exception");
  }
  return 1;
}

std::vector<at::Tensor> tensors(at::Tensor** ts, size_t n) {
  std::vector<at::Tensor> v;
  v.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    v.push_back(*ts[i]);
  }
  return v;
}

// Applies `collective` to the tensors in buckets of at most `bucket_bytes`
// (one flat buffer per run of tensors of the same dtype and device; a
// bucket of one contiguous tensor goes as it is), then copies each bucket
// back into its tensors, `post` applied to the flat buffer first.
template <typename C, typename P>
void bucketed(
    const std::vector<at::Tensor>& ts,
    size_t bucket_bytes,
    C&& collective,
    P&& post) {
  size_t i = 0;
  while (i < ts.size()) {
    size_t j = i;
    size_t bytes = 0;
    while (j < ts.size() && ts[j].scalar_type() == ts[i].scalar_type() &&
           ts[j].device() == ts[i].device() &&
           (j == i || bytes + ts[j].nbytes() <= bucket_bytes)) {
      bytes += ts[j].nbytes();
      ++j;
    }
    if (j == i + 1 && ts[i].is_contiguous()) {
      std::vector<at::Tensor> one = {ts[i]};
      collective(one);
      post(one[0]);
    } else {
      std::vector<at::Tensor> flat_parts;
      for (size_t k = i; k < j; ++k) {
        flat_parts.push_back(ts[k].reshape({-1}));
      }
      std::vector<at::Tensor> flat = {at::cat(flat_parts)};
      collective(flat);
      post(flat[0]);
      int64_t offset = 0;
      for (size_t k = i; k < j; ++k) {
        int64_t n = ts[k].numel();
        at::Tensor dst = ts[k];
        dst.copy_(flat[0].narrow(0, offset, n).view(ts[k].sizes()));
        offset += n;
      }
    }
    i = j;
  }
}

} // namespace

extern "C" {

void vadf_dist_free_error(char* err) {
  std::free(err);
}

vadf_pg* vadf_pg_new(
    const char* host,
    uint16_t port,
    int rank,
    int world,
    int64_t timeout_ms,
    const char* interface_name,
    int serve_store,
    char** err) {
  vadf_pg* out = nullptr;
  guarded(err, [&] {
    auto timeout = std::chrono::milliseconds(timeout_ms);
    c10d::TCPStoreOptions so;
    so.port = port;
    // Rank 0 serves the store, unless torchrun's agent already does
    // (TORCHELASTIC_USE_AGENT_STORE): then every rank is a client.
    so.isServer = serve_store != 0 && rank == 0;
    so.numWorkers = static_cast<size_t>(world);
    so.waitWorkers = true;
    so.timeout = timeout;
    auto tcp = c10::make_intrusive<c10d::TCPStore>(std::string(host), so);
    // Our keys apart from the agent's own.
    c10::intrusive_ptr<c10d::Store> store =
        c10::make_intrusive<c10d::PrefixStore>("vadf/", tcp);
    auto opts = c10d::ProcessGroupGloo::Options::create(timeout);
    if (interface_name != nullptr && interface_name[0] != '\0') {
      opts->devices.push_back(
          c10d::ProcessGroupGloo::createDeviceForInterface(interface_name));
    } else {
      opts->devices.push_back(
          c10d::ProcessGroupGloo::createDefaultDevice());
    }
    auto pg = c10::make_intrusive<c10d::ProcessGroupGloo>(
        store, rank, world, opts);
    if (pg->getBackendName() != "gloo" || pg->getRank() != rank ||
        pg->getSize() != world) {
      throw std::runtime_error(
          "the process group libtorch built does not answer as gloo with "
          "this rank and size: the shim's declarations of "
          "ProcessGroupGloo do not match this libtorch");
    }
    out = new vadf_pg{store, pg, world};
  });
  return out;
}

void vadf_pg_free(vadf_pg* pg) {
  delete pg;
}

int vadf_pg_all_reduce(
    vadf_pg* pg,
    at::Tensor** ts,
    size_t n,
    int average,
    size_t bucket_bytes,
    char** err) {
  return guarded(err, [&] {
    bucketed(
        tensors(ts, n),
        bucket_bytes,
        [&](std::vector<at::Tensor>& v) {
          c10d::AllreduceOptions o;
          o.reduceOp = c10d::ReduceOp::SUM;
          pg->pg->allreduce(v, o)->wait();
        },
        [&](at::Tensor& flat) {
          if (average != 0) {
            flat.div_(pg->world);
          }
        });
  });
}

int vadf_pg_broadcast(
    vadf_pg* pg,
    at::Tensor** ts,
    size_t n,
    int root,
    size_t bucket_bytes,
    char** err) {
  return guarded(err, [&] {
    bucketed(
        tensors(ts, n),
        bucket_bytes,
        [&](std::vector<at::Tensor>& v) {
          c10d::BroadcastOptions o;
          o.rootRank = root;
          pg->pg->broadcast(v, o)->wait();
        },
        [](at::Tensor&) {});
  });
}

int vadf_pg_barrier(vadf_pg* pg, char** err) {
  return guarded(err, [&] { pg->pg->barrier()->wait(); });
}

int vadf_pg_all_gather(
    vadf_pg* pg,
    at::Tensor* input,
    at::Tensor** outputs,
    char** err) {
  return guarded(err, [&] {
    std::vector<std::vector<at::Tensor>> out = {
        tensors(outputs, static_cast<size_t>(pg->world))};
    std::vector<at::Tensor> in = {*input};
    pg->pg->allgather(out, in)->wait();
  });
}

} // extern "C"
