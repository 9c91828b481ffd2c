/*
 * line: an environment written in C against reverie.h only.
 *
 * A bead on a line: x in [-1, 1], action a in [-1, 1] moves it by 0.1 * a, the goal g is drawn
 * each episode. Reward 1 - |x - g| / 2 per step; 50 steps per episode; no terminal states.
 * Observations: state [x, g] and a 64x64 RGB frame (grey background, green goal column,
 * red bead column). Config: optional `seed = <integer>`.
 *
 * Build: cc -shared -fPIC -O2 -I sdk/include examples/c/env_line.c -o libline.so
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "reverie.h"

#define SIZE 64
#define STEPS 50

typedef struct line_env {
  uint64_t rng;
  float x, goal;
  uint32_t t;
  char error[256];
} line_env;

static float uniform(line_env *e, float lo, float hi) {
  e->rng = e->rng * 6364136223846793005ULL + 1442695040888963407ULL; /* LCG, top bits */
  return lo + (hi - lo) * (float)(e->rng >> 40) / (float)(1ULL << 24);
}

static rv_status fail(line_env *e, rv_status st, const char *msg) {
  snprintf(e->error, sizeof e->error, "%s", msg);
  return st;
}

static void observe(const line_env *e, const rv_obs_t *obs) {
  if (!obs) return;
  if (obs->state) {
    obs->state[0] = e->x;
    obs->state[1] = e->goal;
  }
  if (obs->pixels) {
    int bx = (int)((e->x + 1.0f) * 0.5f * (SIZE - 1));
    int gx = (int)((e->goal + 1.0f) * 0.5f * (SIZE - 1));
    for (int y = 0; y < SIZE; y++)
      for (int x = 0; x < SIZE; x++) {
        uint8_t *p = obs->pixels + 3 * (y * SIZE + x);
        int bead = abs(x - bx) <= 2 && y > 24 && y < 40, goal = abs(x - gx) <= 1;
        p[0] = bead ? 220 : 50;
        p[1] = goal && !bead ? 200 : 50;
        p[2] = 50;
      }
  }
}

static rv_status create(const rv_host_t *host, const char *config, rv_instance_t **out, char *error,
                        size_t cap) {
  (void)host;
  unsigned long long seed = 0;
  if (config && *config) {
    char extra;
    if (sscanf(config, " seed = %llu %c", &seed, &extra) != 1) {
      snprintf(error, cap, "line config: expected `seed = <integer>`, got `%s`", config);
      return RV_ERR_CONFIG;
    }
  }
  line_env *e = calloc(1, sizeof *e);
  if (!e) {
    snprintf(error, cap, "line: out of memory");
    return RV_ERR_INTERNAL;
  }
  e->rng = seed;
  e->t = STEPS; /* no episode until reset */
  *out = (rv_instance_t *)e;
  return RV_OK;
}

static void destroy(rv_instance_t *inst) { free(inst); }

static const char *last_error(const rv_instance_t *inst) {
  return inst ? ((const line_env *)inst)->error : "instance is NULL";
}

static rv_status spec(const rv_instance_t *inst, rv_env_spec_t *out) {
  (void)inst;
  rv_env_spec_t s = {.struct_size = sizeof s, .action_dim = 1, .obs_height = SIZE, .obs_width = SIZE,
                     .obs_channels = 3, .state_dim = 2, .action_repeat = 1, .max_steps = STEPS};
  *out = s;
  return RV_OK;
}

static rv_status reset(rv_instance_t *inst, const rv_obs_t *obs) {
  line_env *e = (line_env *)inst;
  e->x = uniform(e, -1.0f, 1.0f);
  e->goal = uniform(e, -0.8f, 0.8f);
  e->t = 0;
  observe(e, obs);
  return RV_OK;
}

static rv_status step(rv_instance_t *inst, const float *action, uint32_t len, const rv_obs_t *obs,
                      rv_step_result_t *out) {
  line_env *e = (line_env *)inst;
  if (len != 1 || !action) return fail(e, RV_ERR_INVALID_ARGUMENT, "line takes exactly 1 action value");
  if (!isfinite(action[0])) return fail(e, RV_ERR_NON_FINITE, "action[0] is not finite");
  if (action[0] < -1.0f || action[0] > 1.0f) return fail(e, RV_ERR_INVALID_ARGUMENT, "action[0] is outside [-1, 1]");
  if (e->t >= STEPS) return fail(e, RV_ERR_INVALID_ARGUMENT, "the episode is over; call reset");
  e->x = fminf(1.0f, fmaxf(-1.0f, e->x + 0.1f * action[0]));
  e->t++;
  observe(e, obs);
  rv_step_result_t r = {.struct_size = sizeof r, .reward = 1.0f - fabsf(e->x - e->goal) / 2.0f,
                        .discount = 1.0f, .is_last = e->t >= STEPS};
  *out = r;
  return RV_OK;
}

static const rv_env_vtable_t VTABLE = {
    .struct_size = sizeof(rv_env_vtable_t),
    .create = create,
    .destroy = destroy,
    .last_error = last_error,
    .spec = spec,
    .reset = reset,
    .step = step,
};

static const rv_descriptor_t DESCRIPTORS[] = {{
    .struct_size = sizeof(rv_descriptor_t),
    .kind = RV_KIND_ENV,
    .id = "org.reverie.example.c.line",
    .version = "0.1.0",
    .name = "line (C)",
    .description = "Example env in C: a bead on a line moving to a goal, with a 64x64 frame",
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
