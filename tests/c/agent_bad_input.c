/*
 * Feeds libreverie_c every bad input a C host can make and checks each call's status and a piece
 * of its message. Prints `ok <case>` (with the message for an error) or `FAIL <case>: ...` per
 * case; exits 1 if any failed.
 *
 *   agent_bad_input <state-run> <pixel-run> <missing> <not-safetensors> <truncated> <nan-file>
 *                   <nan-tensor> <format-99-file>
 *
 * <state-run> and <pixel-run> are run folders of the point mass (tiny and tiny-pixels presets);
 * the others are agent.safetensors paths made by tests/capi.rs.
 */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "reverie.h"
#include "reverie_agent.h"

/* The layouts version 1 froze, with `device` appended to the options since
 * (runtime/capi/src/lib.rs asserts the same on the Rust side). */
_Static_assert(sizeof(rv_agent_options_t) == 64, "rv_agent_options_t layout");
_Static_assert(offsetof(rv_agent_options_t, device) == 56, "rv_agent_options_t.device");
_Static_assert(sizeof(rv_agent_obs_t) == 40, "rv_agent_obs_t layout");
_Static_assert(sizeof(rv_agent_spec_t) == 40, "rv_agent_spec_t layout");

static int failures;

static void fail(const char *name, const char *why) {
  printf("FAIL %s: %s\n", name, why);
  failures++;
}

/* Checks a call's status, then that the message (rv_agent_last_error(h)) holds each of `subs`. */
static void check(const char *name, rv_status got, rv_status want, rv_agent_t h, const char *sub1,
                  const char *sub2) {
  const char *msg = rv_agent_last_error(h);
  char why[2048];
  if (got != want) {
    snprintf(why, sizeof why, "status %d, expected %d; message \"%s\"", got, want, msg);
    fail(name, why);
    return;
  }
  const char *subs[2] = {sub1, sub2};
  for (int i = 0; i < 2; i++)
    if (subs[i] && !strstr(msg, subs[i])) {
      snprintf(why, sizeof why, "message \"%s\" lacks \"%s\"", msg, subs[i]);
      fail(name, why);
      return;
    }
  if (want == RV_OK)
    printf("ok %s\n", name);
  else
    printf("ok %s: %s\n", name, msg);
}

static void truth(const char *name, int ok, const char *why) {
  if (ok)
    printf("ok %s\n", name);
  else
    fail(name, why);
}

static rv_agent_t open_or_die(const char *path) {
  rv_agent_t h = 0;
  char err[1024];
  if (rv_agent_open(path, NULL, &h, err, sizeof err) != RV_OK) {
    printf("FAIL open %s: %s\n", path, err);
    exit(1);
  }
  return h;
}

static void open_cases(char **argv) {
  const char *good = argv[1];
  rv_agent_t h = 777;
  char err[1024] = "";
  check("open_null_checkpoint", rv_agent_open(NULL, NULL, &h, err, sizeof err),
        RV_ERR_INVALID_ARGUMENT, 0, "checkpoint is NULL", NULL);
  truth("open_error_buffer_matches", strcmp(err, rv_agent_last_error(0)) == 0,
        "the error buffer and rv_agent_last_error(0) differ");
  check("open_null_out", rv_agent_open(good, NULL, NULL, err, sizeof err), RV_ERR_INVALID_ARGUMENT,
        0, "out is NULL", NULL);
  check("open_missing_file", rv_agent_open(argv[3], NULL, &h, err, sizeof err), RV_ERR_IO, 0,
        argv[3], NULL);
  check("open_not_safetensors", rv_agent_open(argv[4], NULL, &h, err, sizeof err), RV_ERR_IO, 0,
        argv[4], "not a safetensors file");
  check("open_truncated", rv_agent_open(argv[5], NULL, &h, err, sizeof err), RV_ERR_IO, 0, argv[5],
        NULL);
  check("open_nan_weight", rv_agent_open(argv[6], NULL, &h, err, sizeof err), RV_ERR_IO, 0, argv[6],
        argv[7]);
  check("open_format_99", rv_agent_open(argv[8], NULL, &h, err, sizeof err), RV_ERR_IO, 0, "99",
        NULL);
  truth("open_failure_leaves_out", h == 777, "a failed open wrote *out");

  char small[8];
  check("open_small_error_buffer", rv_agent_open(NULL, NULL, &h, small, sizeof small),
        RV_ERR_INVALID_ARGUMENT, 0, NULL, NULL);
  truth("open_small_error_buffer_terminated", strlen(small) == sizeof small - 1,
        "the message was not cut to the buffer and NUL-terminated");

  rv_agent_options_t o;
  check("options_default_null", rv_agent_options_default(NULL), RV_ERR_INVALID_ARGUMENT, 0,
        "out is NULL", NULL);
  rv_agent_options_default(&o);
  truth("options_default", o.struct_size == sizeof o && o.batch == 1 && !o.planner,
        "rv_agent_options_default filled unexpected values");
  o.struct_size = 8;
  check("open_options_struct_size", rv_agent_open(good, &o, &h, err, sizeof err),
        RV_ERR_INVALID_ARGUMENT, 0, "options->struct_size is 8", NULL);
  rv_agent_options_default(&o);
  o.batch = 0;
  check("open_batch_0", rv_agent_open(good, &o, &h, err, sizeof err), RV_ERR_INVALID_ARGUMENT, 0,
        "batch", NULL);
  rv_agent_options_default(&o);
  o.planner = "org.example.no_such_planner";
  check("open_unknown_planner", rv_agent_open(good, &o, &h, err, sizeof err), RV_ERR_CONFIG, 0,
        "org.example.no_such_planner", NULL);
  rv_agent_options_default(&o);
  o.budget_ms = -1.0;
  check("open_negative_budget", rv_agent_open(good, &o, &h, err, sizeof err),
        RV_ERR_INVALID_ARGUMENT, 0, "budget_ms", NULL);
  rv_agent_options_default(&o);
  o.device = "gpu";
  check("open_malformed_device", rv_agent_open(good, &o, &h, err, sizeof err),
        RV_ERR_INVALID_ARGUMENT, 0, "device `gpu`", "expected cpu, cuda or cuda:N");
  /* This test runs against the default (CPU-only) build. */
  rv_agent_options_default(&o);
  o.device = "cuda:0";
  check("open_cuda_without_the_feature", rv_agent_open(good, &o, &h, err, sizeof err),
        RV_ERR_INVALID_ARGUMENT, 0, "device cuda:0", "--features cuda");
  truth("open_failures_leave_out", h == 777, "a failed open wrote *out");
  /* A caller built against the first layout stamps 56 bytes, before `device`: what lies after
   * them is never read. */
  rv_agent_options_default(&o);
  o.struct_size = 56;
  o.device = "gpu";
  check("open_version_1_options", rv_agent_open(good, &o, &h, err, sizeof err), RV_OK, 0, NULL,
        NULL);
  rv_agent_close(h);
}

static void state_agent_cases(const char *run) {
  rv_agent_t h = open_or_die(run);
  rv_agent_spec_t spec = {.struct_size = sizeof spec};
  check("spec_null", rv_agent_spec(h, NULL), RV_ERR_INVALID_ARGUMENT, h, "out is NULL", NULL);
  rv_agent_spec_t bad = {.struct_size = 4};
  check("spec_struct_size", rv_agent_spec(h, &bad), RV_ERR_INVALID_ARGUMENT, h,
        "out->struct_size is 4", NULL);
  check("spec", rv_agent_spec(h, &spec), RV_OK, h, NULL, NULL);
  truth("spec_values",
        spec.obs_kind == RV_AGENT_OBS_STATE && spec.state_dim == 6 && spec.action_dim == 2 &&
            spec.batch == 1 && spec.height == 0 && spec.frames > 0,
        "the spec is not the point mass's (state 6, action 2, batch 1)");
  float low[2], high[2];
  check("bounds_small", rv_agent_action_bounds(h, low, high, 1), RV_ERR_BUFFER_TOO_SMALL, h,
        "the action has 2", NULL);
  check("bounds_null", rv_agent_action_bounds(h, NULL, high, 2), RV_ERR_INVALID_ARGUMENT, h,
        "low is NULL", NULL);
  check("bounds", rv_agent_action_bounds(h, low, high, 2), RV_OK, h, NULL, NULL);
  truth("bounds_values", low[0] < high[0] && low[1] < high[1], "low is not below high");
  const char *env = rv_agent_env_id(h), *planner = rv_agent_planner_id(h);
  truth("env_id", env && strcmp(env, "org.reverie.env.pointmass") == 0, "env id is not pointmass");
  truth("planner_id", planner && *planner, "no planner id");
  /* The env config the checkpoint records: the tiny preset's point mass, as trained. */
  const char *env_config = rv_agent_env_config(h);
  truth("env_config",
        env_config && strstr(env_config, "state = true") && strstr(env_config, "max_steps = 100"),
        "the env config is not the tiny preset's point mass");
  truth("env_config_stable", rv_agent_env_config(h) == env_config,
        "the env config moved between calls");
  truth("env_config_invalid_handle", rv_agent_env_config(0) == NULL,
        "handle 0 has an env config");

  float s[6] = {0.1f, -0.2f, 0.0f, 0.0f, 0.3f, 0.3f}, a[2], a2[2];
  rv_agent_obs_t obs = {.struct_size = sizeof obs, .state = s, .state_len = 6};
  check("reset", rv_agent_reset(h), RV_OK, h, NULL, NULL);
  check("step_null_obs", rv_agent_step(h, NULL, a, 2), RV_ERR_INVALID_ARGUMENT, h, "obs is NULL",
        NULL);
  rv_agent_obs_t unstamped = obs;
  unstamped.struct_size = 0;
  check("step_obs_struct_size", rv_agent_step(h, &unstamped, a, 2), RV_ERR_INVALID_ARGUMENT, h,
        "obs->struct_size is 0", NULL);
  check("step_null_action", rv_agent_step(h, &obs, NULL, 2), RV_ERR_INVALID_ARGUMENT, h,
        "out_action is NULL", NULL);
  check("step_small_action_capacity", rv_agent_step(h, &obs, a, 1), RV_ERR_BUFFER_TOO_SMALL, h,
        "need 2", NULL);
  rv_agent_obs_t pixels_only = {.struct_size = sizeof obs};
  check("step_null_state", rv_agent_step(h, &pixels_only, a, 2), RV_ERR_INVALID_ARGUMENT, h,
        "obs->state is NULL", "6 floats");
  rv_agent_obs_t short_state = obs;
  short_state.state_len = 5;
  check("step_short_state", rv_agent_step(h, &short_state, a, 2), RV_ERR_INVALID_ARGUMENT, h,
        "state", "5");
  s[3] = NAN;
  check("step_nan_state", rv_agent_step(h, &obs, a, 2), RV_ERR_NON_FINITE, h, "state[3]",
        "NaN");
  s[3] = INFINITY;
  check("step_inf_state", rv_agent_step(h, &obs, a, 2), RV_ERR_NON_FINITE, h, "state[3]",
        NULL);
  s[3] = 0.0f;
  check("step_batch_wrong_n", rv_agent_step_batch(h, &obs, 2, a, 2), RV_ERR_INVALID_ARGUMENT, h,
        "n is 2", "1 environments");
  check("step", rv_agent_step(h, &obs, a, 2), RV_OK, h, NULL, NULL);
  truth("step_action_in_bounds",
        isfinite(a[0]) && isfinite(a[1]) && a[0] >= low[0] && a[0] <= high[0] && a[1] >= low[1] &&
            a[1] <= high[1],
        "the action is not finite or not within the bounds");
  check("reset_slot_out_of_range", rv_agent_reset_slot(h, 5), RV_ERR_INVALID_ARGUMENT, h, "5",
        NULL);

  /* The two-call state pattern, and a restored state acting as the saved one did. */
  size_t len = 0;
  check("get_state_null_out_len", rv_agent_get_state(h, NULL, 0, NULL), RV_ERR_INVALID_ARGUMENT, h,
        "out_len is NULL", NULL);
  rv_status st = rv_agent_get_state(h, NULL, 0, &len);
  char need[32];
  snprintf(need, sizeof need, "%zu bytes", len);
  check("get_state_query", st, RV_ERR_BUFFER_TOO_SMALL, h, need, "buf is NULL");
  uint8_t *buf = malloc(len);
  size_t len2 = 0;
  check("get_state_small", rv_agent_get_state(h, buf, len - 1, &len2), RV_ERR_BUFFER_TOO_SMALL, h,
        need, NULL);
  truth("get_state_small_len", len2 == len, "a too-small buffer did not report the length");
  check("get_state", rv_agent_get_state(h, buf, len, &len2), RV_OK, h, NULL, NULL);
  check("step_after_save", rv_agent_step(h, &obs, a, 2), RV_OK, h, NULL, NULL);
  check("set_state", rv_agent_set_state(h, buf, len), RV_OK, h, NULL, NULL);
  check("step_after_restore", rv_agent_step(h, &obs, a2, 2), RV_OK, h, NULL, NULL);
  truth("restore_repeats_the_step", memcmp(a, a2, sizeof a) == 0,
        "the restored agent acted otherwise than the saved one");
  check("set_state_null", rv_agent_set_state(h, NULL, 4), RV_ERR_INVALID_ARGUMENT, h,
        "data is NULL", NULL);
  const uint8_t garbage[16] = "not an agent st";
  check("set_state_garbage", rv_agent_set_state(h, garbage, sizeof garbage), RV_ERR_STATE, h,
        "state", NULL);
  check("set_state_truncated", rv_agent_set_state(h, buf, len / 2), RV_ERR_STATE, h, "state",
        NULL);
  check("step_after_bad_state", rv_agent_step(h, &obs, a, 2), RV_OK, h, NULL, NULL);
  free(buf);

  /* Handles: closed, closed twice, reused slots, never opened. */
  check("close", rv_agent_close(h), RV_OK, h, NULL, NULL);
  check("step_after_close", rv_agent_step(h, &obs, a, 2), RV_ERR_INVALID_ARGUMENT, h, "was closed",
        NULL);
  truth("env_id_after_close", rv_agent_env_id(h) == NULL, "a closed agent still has an env id");
  truth("env_config_after_close", rv_agent_env_config(h) == NULL,
        "a closed agent still has an env config");
  check("close_twice", rv_agent_close(h), RV_ERR_INVALID_ARGUMENT, h, "was closed", NULL);
  rv_agent_t again = open_or_die(run);
  truth("reopen_new_handle", again != h, "a reused slot gave the closed handle back");
  check("old_handle_after_reuse", rv_agent_reset(h), RV_ERR_INVALID_ARGUMENT, h, "was closed",
        NULL);
  check("reopened_works", rv_agent_step(again, &obs, a, 2), RV_OK, again, NULL, NULL);
  check("close_reopened", rv_agent_close(again), RV_OK, again, NULL, NULL);
  check("never_opened", rv_agent_step(12345, &obs, a, 2), RV_ERR_INVALID_ARGUMENT, 12345,
        "12345 is not a handle", NULL);
  check("close_never_opened", rv_agent_close(12345), RV_ERR_INVALID_ARGUMENT, 0,
        "12345 is not a handle", NULL);
  check("handle_zero", rv_agent_reset(0), RV_ERR_INVALID_ARGUMENT, 0, "agent 0 is never", NULL);
  check("spec_never_opened", rv_agent_spec(12345, &spec), RV_ERR_INVALID_ARGUMENT, 0, "12345",
        NULL);
}

static void pixel_agent_cases(const char *run) {
  rv_agent_t h = open_or_die(run);
  rv_agent_spec_t spec = {.struct_size = sizeof spec};
  check("pixels_spec", rv_agent_spec(h, &spec), RV_OK, h, NULL, NULL);
  truth("pixels_spec_values",
        spec.obs_kind == RV_AGENT_OBS_PIXELS && spec.height == 32 && spec.width == 32 &&
            spec.channels == 3 && spec.state_dim == 0,
        "the spec is not 32x32x3 pixels");
  size_t frame = 32 * 32 * 3;
  uint8_t *px = calloc(frame, 1);
  float a[2];
  rv_agent_obs_t obs = {.struct_size = sizeof obs, .pixels = px, .pixels_len = frame};
  rv_agent_obs_t state_only = {.struct_size = sizeof obs};
  check("pixels_null", rv_agent_step(h, &state_only, a, 2), RV_ERR_INVALID_ARGUMENT, h,
        "obs->pixels is NULL", "32x32x3");
  rv_agent_obs_t short_frame = obs;
  short_frame.pixels_len = frame - 100;
  check("pixels_short", rv_agent_step(h, &short_frame, a, 2), RV_ERR_INVALID_ARGUMENT, h, "3072",
        "2972");
  check("pixels_step", rv_agent_step(h, &obs, a, 2), RV_OK, h, NULL, NULL);
  truth("pixels_action_finite", isfinite(a[0]) && isfinite(a[1]), "the action is not finite");
  check("pixels_close", rv_agent_close(h), RV_OK, h, NULL, NULL);
  free(px);
}

int main(int argc, char **argv) {
  if (argc != 9) {
    fprintf(stderr, "usage: %s <state-run> <pixel-run> <missing> <not-safetensors> <truncated> "
                    "<nan-file> <nan-tensor> <format-99-file>\n", argv[0]);
    return 2;
  }
  open_cases(argv);
  state_agent_cases(argv[1]);
  pixel_agent_cases(argv[2]);
  printf("%d failed\n", failures);
  return failures ? 1 : 0;
}
