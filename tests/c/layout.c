/* Prints `name size` for every ABI struct, as the C compiler lays it out from reverie.h. */
#include <stdio.h>
#include "reverie.h"

#define P(t) printf(#t " %zu\n", sizeof(t))
int main(void) {
  P(rv_tensor_t); P(rv_named_tensor_t); P(rv_tensor_list_t); P(rv_metric_t); P(rv_metrics_t);
  P(rv_writer_t); P(rv_host_t); P(rv_descriptor_t); P(rv_plugin_entry_t); P(rv_explorer_dims_t);
  P(rv_explorer_vtable_t); P(rv_planner_spec_t); P(rv_model_t); P(rv_planner_vtable_t);
  P(rv_env_spec_t); P(rv_obs_t); P(rv_step_result_t); P(rv_env_vtable_t);
  return 0;
}
