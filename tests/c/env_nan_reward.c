/*
 * An env whose reward is always NaN, for the reward-free test: reward-free training must never
 * read the reward, while supervised training must refuse it. A bead on a line moved by the
 * action (state [x, t/50]), 50 steps an episode. Config ignored.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "reverie.h"

#define STEPS 50

typedef struct nan_env {
  float x;
  uint32_t t;
  char error[128];
} nan_env;

static rv_status create(const rv_host_t *host, const char *config, rv_instance_t **out, char *error,
                        size_t cap) {
  (void)host;
  (void)config;
  nan_env *e = calloc(1, sizeof *e);
  if (!e) {
    snprintf(error, cap, "nan_reward_env: out of memory");
    return RV_ERR_INTERNAL;
  }
  e->t = STEPS;
  *out = (rv_instance_t *)e;
  return RV_OK;
}

static void destroy(rv_instance_t *inst) { free(inst); }

static const char *last_error(const rv_instance_t *inst) {
  return inst ? ((const nan_env *)inst)->error : "instance is NULL";
}

static rv_status spec(const rv_instance_t *inst, rv_env_spec_t *out) {
  (void)inst;
  rv_env_spec_t s = {.struct_size = sizeof s, .action_dim = 1, .state_dim = 2, .action_repeat = 1,
                     .max_steps = STEPS};
  *out = s;
  return RV_OK;
}

static void observe(const nan_env *e, const rv_obs_t *obs) {
  if (obs && obs->state) {
    obs->state[0] = e->x;
    obs->state[1] = (float)e->t / STEPS;
  }
}

static rv_status reset(rv_instance_t *inst, const rv_obs_t *obs) {
  nan_env *e = (nan_env *)inst;
  e->x = 0.25f;
  e->t = 0;
  observe(e, obs);
  return RV_OK;
}

static rv_status step(rv_instance_t *inst, const float *action, uint32_t len, const rv_obs_t *obs,
                      rv_step_result_t *out) {
  nan_env *e = (nan_env *)inst;
  if (len != 1 || !action) {
    snprintf(e->error, sizeof e->error, "nan_reward_env takes 1 action value");
    return RV_ERR_INVALID_ARGUMENT;
  }
  e->x = fminf(1.0f, fmaxf(-1.0f, e->x + 0.1f * action[0]));
  e->t++;
  observe(e, obs);
  rv_step_result_t r = {.struct_size = sizeof r, .reward = NAN, .discount = 1.0f,
                        .is_last = e->t >= STEPS};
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
    .id = "org.reverie.test.nan_reward_env",
    .version = "0.0.1",
    .name = "nan reward env (C)",
    .description = "an env whose reward is NaN on purpose",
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
