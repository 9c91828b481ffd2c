/*
 * featnorm: an explorer written in C against reverie.h only.
 *
 * Intrinsic reward r = scale * mean_d(feat[..., d]^2) for imagined features [N, T, D] (and for
 * replayed ones through `relabel`), with its exact vector-Jacobian product
 * dL/dfeat = g * scale * 2 * feat / D. `train` keeps a running mean of the batch reward, which is
 * the instance's state (saved and loaded as 16 bytes). Config: optional `scale = <float>`.
 *
 * Build: cc -shared -fPIC -O2 -I sdk/include examples/c/explorer_featnorm.c -o libfeatnorm.so
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "reverie.h"

typedef struct featnorm {
  double scale;
  double mean;  /* running mean of the batch reward */
  double count; /* batches seen */
  char error[256];
} featnorm;

static int fail(featnorm *s, rv_status st, const char *msg) {
  snprintf(s->error, sizeof s->error, "%s", msg);
  return st;
}

/* Finds input `name`, checks it is f32 of rank 3, returns its data and sets n, t, d. */
static const float *find_feat(featnorm *s, const rv_tensor_list_t *in, const char *name, int64_t *n,
                              int64_t *t, int64_t *d, rv_status *st) {
  for (uint32_t i = 0; in && i < in->count; i++) {
    const rv_named_tensor_t *it = &in->items[i];
    if (it->name && strcmp(it->name, name) == 0) {
      if (it->tensor.dtype != RV_DTYPE_F32 || it->tensor.rank != 3) {
        *st = fail(s, RV_ERR_INVALID_ARGUMENT, "input `feat` must be f32 [N, T, D]");
        return NULL;
      }
      *n = it->tensor.shape[0];
      *t = it->tensor.shape[1];
      *d = it->tensor.shape[2];
      return (const float *)it->tensor.data;
    }
  }
  *st = fail(s, RV_ERR_INVALID_ARGUMENT, "missing input tensor `feat`");
  return NULL;
}

static rv_status create(const rv_host_t *host, const char *config, const rv_explorer_dims_t *dims,
                        rv_instance_t **out, char *error, size_t cap) {
  (void)host;
  (void)dims;
  double scale = 1.0;
  if (config && *config) {
    char extra;
    if (sscanf(config, " scale = %lf %c", &scale, &extra) != 1 || !isfinite(scale)) {
      snprintf(error, cap, "featnorm config: expected `scale = <float>`, got `%s`", config);
      return RV_ERR_CONFIG;
    }
  }
  featnorm *s = calloc(1, sizeof *s);
  if (!s) {
    snprintf(error, cap, "featnorm: out of memory");
    return RV_ERR_INTERNAL;
  }
  s->scale = scale;
  *out = (rv_instance_t *)s;
  return RV_OK;
}

static void destroy(rv_instance_t *inst) { free(inst); }

static const char *last_error(const rv_instance_t *inst) {
  return inst ? ((const featnorm *)inst)->error : "instance is NULL";
}

/* r[i] = scale * mean_d feat[i, d] for each of the n*t rows. */
static void rewards(const featnorm *s, const float *f, int64_t rows, int64_t d, float *r) {
  for (int64_t i = 0; i < rows; i++) {
    double acc = 0.0;
    for (int64_t k = 0; k < d; k++) acc += (double)f[i * d + k] * f[i * d + k];
    r[i] = (float)(s->scale * acc / (double)d);
  }
}

static rv_status reward_into(rv_instance_t *inst, const rv_tensor_list_t *in, const rv_tensor_t *out) {
  featnorm *s = (featnorm *)inst;
  int64_t n, t, d;
  rv_status st = RV_OK;
  const float *f = find_feat(s, in, "feat", &n, &t, &d, &st);
  if (!f) return st;
  if (!out || out->rank != 2 || out->shape[0] != n || out->shape[1] != t)
    return fail(s, RV_ERR_INVALID_ARGUMENT, "out_reward must be [N, T] like feat");
  rewards(s, f, n * t, d, (float *)out->data);
  return RV_OK;
}

static rv_status train(rv_instance_t *inst, const rv_tensor_list_t *in, rv_metrics_t *metrics) {
  featnorm *s = (featnorm *)inst;
  int64_t n, t, d;
  rv_status st = RV_OK;
  const float *f = find_feat(s, in, "feat", &n, &t, &d, &st);
  if (!f) return st;
  float *r = malloc(sizeof(float) * (size_t)(n * t > 0 ? n * t : 1));
  if (!r) return fail(s, RV_ERR_INTERNAL, "out of memory");
  rewards(s, f, n * t, d, r);
  double batch = 0.0;
  for (int64_t i = 0; i < n * t; i++) batch += r[i];
  free(r);
  batch = n * t > 0 ? batch / (double)(n * t) : 0.0;
  s->count += 1.0;
  s->mean += (batch - s->mean) / s->count;
  if (metrics && metrics->capacity >= 1) {
    snprintf(metrics->items[0].name, RV_METRIC_NAME_LEN, "featnorm_reward_mean");
    metrics->items[0].value = s->mean;
    metrics->count = 1;
  }
  return RV_OK;
}

static rv_status reward_vjp(rv_instance_t *inst, const rv_tensor_list_t *in, const rv_tensor_t *g,
                            const rv_tensor_list_t *out) {
  featnorm *s = (featnorm *)inst;
  int64_t n, t, d;
  rv_status st = RV_OK;
  const float *f = find_feat(s, in, "feat", &n, &t, &d, &st);
  if (!f) return st;
  if (!g || g->rank != 2 || g->shape[0] != n || g->shape[1] != t)
    return fail(s, RV_ERR_INVALID_ARGUMENT, "grad_reward must be [N, T] like feat");
  const float *gr = (const float *)g->data;
  for (uint32_t i = 0; out && i < out->count; i++) {
    if (strcmp(out->items[i].name, "feat") != 0)
      return fail(s, RV_ERR_INVALID_ARGUMENT, "featnorm is differentiable only in `feat`");
    float *dx = (float *)out->items[i].tensor.data;
    for (int64_t row = 0; row < n * t; row++)
      for (int64_t k = 0; k < d; k++)
        dx[row * d + k] = (float)(gr[row] * s->scale * 2.0 * f[row * d + k] / (double)d);
  }
  return RV_OK;
}

static rv_status save(const rv_instance_t *inst, const rv_writer_t *w) {
  const featnorm *s = (const featnorm *)inst;
  double state[2] = {s->mean, s->count};
  return w->write(w->ctx, (const uint8_t *)state, sizeof state);
}

static rv_status load(rv_instance_t *inst, const uint8_t *data, size_t len) {
  featnorm *s = (featnorm *)inst;
  double state[2];
  if (len != sizeof state) return fail(s, RV_ERR_STATE, "featnorm state must be 16 bytes");
  memcpy(state, data, sizeof state);
  s->mean = state[0];
  s->count = state[1];
  return RV_OK;
}

static const rv_explorer_vtable_t VTABLE = {
    .struct_size = sizeof(rv_explorer_vtable_t),
    .create = create,
    .destroy = destroy,
    .last_error = last_error,
    .train = train,
    .relabel = reward_into,
    .reward = reward_into,
    .reward_vjp = reward_vjp,
    .save = save,
    .load = load,
};

static const char *const INPUTS[] = {"feat"};

static const rv_descriptor_t DESCRIPTORS[] = {{
    .struct_size = sizeof(rv_descriptor_t),
    .kind = RV_KIND_EXPLORER,
    .flags = RV_CAP_RELABEL | RV_CAP_REWARD | RV_CAP_REWARD_VJP | RV_CAP_STATE,
    .id = "org.reverie.example.c.featnorm",
    .version = "0.1.0",
    .name = "featnorm (C)",
    .description = "Example explorer in C: reward = scale * mean(feat^2), with its exact VJP",
    .input_count = 1,
    .inputs = INPUTS,
    .vtable = &VTABLE,
}};

static const rv_plugin_entry_t ENTRY = {
    .struct_size = sizeof(rv_plugin_entry_t),
    .abi_version = RV_ABI_VERSION,
    .sdk_version = "reverie.h (C)",
    .plugin_count = 1,
    .plugins = DESCRIPTORS,
};

RV_EXPORT const rv_plugin_entry_t *rv_plugin_entry(uint32_t host_abi_version, uint32_t *plugin_abi_version) {
  if (plugin_abi_version) *plugin_abi_version = RV_ABI_VERSION;
  return host_abi_version == RV_ABI_VERSION ? &ENTRY : NULL;
}
