/* Descriptors with one defect each, chosen by -DDEFECT=n at compile time. */
#include <stddef.h>
#include "reverie.h"

static rv_status create(const rv_host_t *h, const char *c, const rv_explorer_dims_t *d, rv_instance_t **o,
                        char *e, size_t n) {
  (void)h; (void)c; (void)d; (void)o; (void)e; (void)n;
  return RV_ERR_INTERNAL;
}
static void destroy(rv_instance_t *i) { (void)i; }
static const char *last_error(const rv_instance_t *i) { (void)i; return ""; }
static rv_status train(rv_instance_t *i, const rv_tensor_list_t *in, rv_metrics_t *m) {
  (void)i; (void)in; (void)m;
  return RV_OK;
}

/* DEFECT 4 and 5: a vtable of ABI 1 before `regress_context` was appended. Its struct_size ends
   before the field, which holds a function here all the same: the host must not read it, so the
   plugin loads without the capability (4), and a flag claiming it is refused (5). */
#if DEFECT == 4 || DEFECT == 5
static rv_status regress(rv_instance_t *i, const rv_tensor_list_t *in, const rv_tensor_t *o) {
  (void)i; (void)in; (void)o;
  return RV_OK;
}
#define VTABLE_SIZE offsetof(rv_explorer_vtable_t, regress_context)
#define REGRESS regress
#else
#define VTABLE_SIZE sizeof(rv_explorer_vtable_t)
#define REGRESS NULL
#endif

__attribute__((unused)) static const rv_explorer_vtable_t VTABLE = {
    .struct_size = VTABLE_SIZE, .create = create, .destroy = destroy,
    .last_error = last_error, .train = train, .regress_context = REGRESS,
};

/* DEFECT 3: a vtable of its struct_size alone (8 bytes claimed, 4 there): the host must read
   the size and stop, never view the rest. */
#if DEFECT == 3
static const uint32_t SHORT_VTABLE = 8;
#define VTABLE_PTR &SHORT_VTABLE
#else
#define VTABLE_PTR &VTABLE
#endif

#if DEFECT == 1 /* an unknown kind */
#define KIND 7
#else
#define KIND RV_KIND_EXPLORER
#endif
#if DEFECT == 2 /* claims a reward function it does not have */
#define FLAGS RV_CAP_REWARD
#elif DEFECT == 5
#define FLAGS RV_CAP_REGRESS_CONTEXT
#else
#define FLAGS 0
#endif

static const rv_descriptor_t DESCRIPTORS[] = {{
    .struct_size = sizeof(rv_descriptor_t), .kind = KIND, .flags = FLAGS,
    .id = "org.reverie.test.bad", .version = "0.1.0", .name = "bad", .description = "defective",
    .vtable = VTABLE_PTR,
}};

static const rv_plugin_entry_t ENTRY = {
    .struct_size = sizeof(rv_plugin_entry_t), .abi_version = RV_ABI_VERSION, .sdk_version = "test",
    .plugin_count = 1, .plugins = DESCRIPTORS,
};

RV_EXPORT const rv_plugin_entry_t *rv_plugin_entry(uint32_t host_abi_version, uint32_t *plugin_abi_version) {
  if (plugin_abi_version) *plugin_abi_version = RV_ABI_VERSION;
  return host_abi_version == RV_ABI_VERSION ? &ENTRY : NULL;
}
