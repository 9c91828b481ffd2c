/*
 * host: a C program that embeds a trained reverie agent (reverie_agent.h, -lreverie_c) and runs it
 * on an env plugin loaded with dlopen (reverie.h).
 *
 *   host <checkpoint> <env-plugin.so> [episodes] [planner] [env-config-toml]
 *
 * The env is the one the checkpoint was trained on: the plugin's env rv_agent_env_id names,
 * created with the config rv_agent_env_config gives (task, action repeat, image size, seed as
 * trained), or with env-config-toml instead when given. planner "" is the checkpoint's default.
 * Per episode: reset the env and the agent, then step the agent on the env's observation and the
 * env with the agent's action until is_last; prints each episode's return, then one line
 *   episodes N return_mean R step_ms_p50 X step_ms_p99 Y
 * (the agent's per-step latency, rv_agent_step alone, from clock_gettime(CLOCK_MONOTONIC)).
 *
 * Build: cc -O2 -std=c11 -I sdk/include examples/c/host.c -o host \
 *          -L target/debug -lreverie_c -Wl,-rpath,target/debug -ldl -lm
 * Not a plugin: examples/c/build.rs compiles only the .c files that have a .plugin.toml beside them.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "reverie.h"
#include "reverie_agent.h"

static int die(const char *what, const char *message) {
  fprintf(stderr, "host: %s: %s\n", what, message);
  return 1;
}

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e3 + (double)t.tv_nsec * 1e-6;
}

static int by_value(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* Nearest-rank percentile of n sorted values. */
static double percentile(const double *sorted, size_t n, double p) {
  size_t rank = (size_t)ceil(p / 100.0 * (double)n);
  return sorted[rank == 0 ? 0 : rank - 1];
}

/* The env descriptor `id` of the plugin library at `path`, or NULL with a message on stderr. */
static const rv_descriptor_t *find_env(const char *path, const char *id) {
  void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  if (!lib) {
    die("dlopen", dlerror());
    return NULL;
  }
  rv_plugin_entry_fn entry_fn;
  void *sym = dlsym(lib, "rv_plugin_entry");
  memcpy(&entry_fn, &sym, sizeof entry_fn); /* object to function pointer, as POSIX allows */
  if (!entry_fn) {
    die(path, "no rv_plugin_entry symbol: not a reverie plugin");
    return NULL;
  }
  uint32_t plugin_abi = 0;
  const rv_plugin_entry_t *entry = entry_fn(RV_ABI_VERSION, &plugin_abi);
  if (!entry) {
    fprintf(stderr, "host: %s speaks ABI %u, this host %u\n", path, plugin_abi, RV_ABI_VERSION);
    return NULL;
  }
  for (uint32_t i = 0; i < entry->plugin_count; i++) {
    const rv_descriptor_t *d = &entry->plugins[i];
    if (d->kind == RV_KIND_ENV && strcmp(d->id, id) == 0) {
      const rv_env_vtable_t *v = d->vtable;
      if (v->struct_size < sizeof *v || !v->create || !v->destroy || !v->last_error || !v->spec ||
          !v->reset || !v->step) {
        die(id, "the env vtable is incomplete");
        return NULL;
      }
      return d;
    }
  }
  die(path, "has no env plugin with that id");
  return NULL;
}

int main(int argc, char **argv) {
  if (argc < 3 || argc > 6) {
    fprintf(stderr, "usage: %s <checkpoint> <env-plugin.so> [episodes] [planner] "
                    "[env-config-toml]\n", argv[0]);
    return 2;
  }
  int episodes = argc > 3 ? atoi(argv[3]) : 1;
  if (episodes < 1) return die("episodes", "must be at least 1");

  rv_agent_options_t options;
  rv_agent_options_default(&options);
  if (argc > 4 && *argv[4]) options.planner = argv[4];
  rv_agent_t agent;
  char err[1024];
  if (rv_agent_open(argv[1], &options, &agent, err, sizeof err) != RV_OK) return die("open", err);
  rv_agent_spec_t as = {.struct_size = sizeof as};
  if (rv_agent_spec(agent, &as) != RV_OK) return die("spec", rv_agent_last_error(agent));
  const char *env_id = rv_agent_env_id(agent);
  const char *env_config = argc > 5 ? argv[5] : rv_agent_env_config(agent);
  fprintf(stderr, "host: agent trained on %s for %llu frames, planner %s\n", env_id,
          (unsigned long long)as.frames, rv_agent_planner_id(agent));

  /* The env the checkpoint was trained on, from the plugin the caller gives. */
  const rv_descriptor_t *desc = find_env(argv[2], env_id);
  if (!desc) return 1;
  const rv_env_vtable_t *env = desc->vtable;
  rv_host_t host = {.struct_size = sizeof host, .abi_version = RV_ABI_VERSION};
  rv_instance_t *inst = NULL;
  if (env->create(&host, env_config, &inst, err, sizeof err) != RV_OK)
    return die("env create", err);
  rv_env_spec_t es = {.struct_size = sizeof es};
  if (env->spec(inst, &es) != RV_OK) return die("env spec", env->last_error(inst));

  /* Ask the env for exactly the observation the agent takes. */
  int pixels = as.obs_kind == RV_AGENT_OBS_PIXELS;
  if (as.action_dim != es.action_dim) return die("spec", "the env's action size is not the agent's");
  if (pixels ? (es.obs_height != as.height || es.obs_width != as.width ||
                es.obs_channels != as.channels)
             : es.state_dim != as.state_dim)
    return die("spec", "the env's observation is not the agent's (check the env config)");
  size_t frame = (size_t)as.height * as.width * as.channels;
  uint8_t *px = pixels ? malloc(frame) : NULL;
  float *state = pixels ? NULL : malloc(sizeof(float) * as.state_dim);
  float *action = malloc(sizeof(float) * as.action_dim);
  size_t cap = (size_t)episodes * es.max_steps, count = 0;
  double *lat = malloc(sizeof(double) * (cap ? cap : 1));
  if ((pixels && !px) || (!pixels && !state) || !action || !lat) return die("host", "out of memory");
  rv_obs_t eobs = {.struct_size = sizeof eobs, .pixels = px, .state = state};
  rv_agent_obs_t aobs = {.struct_size = sizeof aobs, .pixels = px, .pixels_len = pixels ? frame : 0,
                         .state = state, .state_len = pixels ? 0 : as.state_dim};

  double total = 0.0;
  for (int ep = 0; ep < episodes; ep++) {
    if (env->reset(inst, &eobs) != RV_OK) return die("env reset", env->last_error(inst));
    if (rv_agent_reset(agent) != RV_OK) return die("reset", rv_agent_last_error(agent));
    double ret = 0.0;
    rv_step_result_t r = {.struct_size = sizeof r};
    do {
      double t0 = now_ms();
      if (rv_agent_step(agent, &aobs, action, as.action_dim) != RV_OK)
        return die("step", rv_agent_last_error(agent));
      double dt = now_ms() - t0;
      if (count == cap) {
        cap = 2 * cap + 1;
        double *grown = realloc(lat, sizeof(double) * cap);
        if (!grown) return die("host", "out of memory");
        lat = grown;
      }
      lat[count++] = dt;
      if (env->step(inst, action, as.action_dim, &eobs, &r) != RV_OK)
        return die("env step", env->last_error(inst));
      ret += r.reward;
    } while (!r.is_last);
    printf("episode %d return %.6f\n", ep, ret);
    total += ret;
  }
  qsort(lat, count, sizeof *lat, by_value);
  printf("episodes %d return_mean %.4f step_ms_p50 %.4f step_ms_p99 %.4f\n", episodes,
         total / episodes, percentile(lat, count, 50.0), percentile(lat, count, 99.0));

  int rc = rv_agent_close(agent) == RV_OK ? 0 : die("close", rv_agent_last_error(0));
  env->destroy(inst);
  free(px);
  free(state);
  free(action);
  free(lat);
  return rc;
}
