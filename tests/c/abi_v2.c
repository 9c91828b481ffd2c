/* A plugin that speaks only reverie ABI 2: it refuses a version-1 host. */
#include "reverie.h"

RV_EXPORT const rv_plugin_entry_t *rv_plugin_entry(uint32_t host_abi_version, uint32_t *plugin_abi_version) {
  (void)host_abi_version;
  if (plugin_abi_version) *plugin_abi_version = 2;
  return NULL;
}
