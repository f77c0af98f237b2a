/* The plan's products at the served student's sizes (about 1.3 MB of fp32 weights), fp32 against fp16
 * weights, the plan's loop, alternating rounds of 2000 calls:
 *     gcc -O3 -march=native reports/node-cost/gemv_fp16.c -o /tmp/gemv_fp16 && /tmp/gemv_fp16 */
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <time.h>
typedef float v8 __attribute__((vector_size(32)));
static inline v8 load8(const float *p) { v8 v; __builtin_memcpy(&v, p, sizeof v); return v; }
static inline v8 loadh8(const uint16_t *p) { return (v8)_mm256_cvtph_ps(_mm_loadu_si128((const __m128i*)p)); }
static void gemv(const float *x, const float *w, float *out, int n, int m) {
  for (int j0 = 0; j0 + 64 <= m; j0 += 64, w += (size_t)n*64) { v8 acc[8]={0};
    for (int i = 0; i < n; ++i) { v8 xi=(v8){0}+x[i]; for (int r=0;r<8;++r) acc[r]+=xi*load8(w+(size_t)i*64+8*r);}
    for (int r=0;r<8;++r) __builtin_memcpy(out+j0+8*r,&acc[r],32);}
}
static void gemvh(const float *x, const uint16_t *w, float *out, int n, int m) {
  for (int j0 = 0; j0 + 64 <= m; j0 += 64, w += (size_t)n*64) { v8 acc[8]={0};
    for (int i = 0; i < n; ++i) { v8 xi=(v8){0}+x[i]; for (int r=0;r<8;++r) acc[r]+=xi*loadh8(w+(size_t)i*64+8*r);}
    for (int r=0;r<8;++r) __builtin_memcpy(out+j0+8*r,&acc[r],32);}
}
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec*1e6+t.tv_nsec/1e3;}
int main(){
  int L[][2]={{64,256},{256,256},{256,256},{256,64},{64,256},{256,256},{256,256},{256,64}};
  int nl=8; float *W[8]; uint16_t *H[8]; float x[256],y[256]; size_t tot=0;
  for(int l=0;l<nl;l++){size_t s=(size_t)L[l][0]*L[l][1];tot+=s;W[l]=malloc(s*4);H[l]=malloc(s*2);
    for(size_t i=0;i<s;i++){W[l][i]=(rand()/(float)RAND_MAX-0.5f)*0.1f;H[l][i]=_cvtss_sh(W[l][i],0);}}
  for(int i=0;i<256;i++)x[i]=0.01f*i;
  printf("weights %zu floats = %.2f MB fp32\n",tot,tot*4/1e6);
  for(int round=0;round<6;round++){
    for(int kind=0;kind<2;kind++){ double best[2000]; int it=2000;
      for(int k=0;k<it;k++){double t=now(); for(int l=0;l<nl;l++){ if(kind) gemvh(x,H[l],y,L[l][0],L[l][1]); else gemv(x,W[l],y,L[l][0],L[l][1]); x[0]+=y[0]*1e-9f;} best[k]=now()-t;}
      // median
      for(int a=0;a<it;a++)for(int b=a+1;b<it;b++)if(best[b]<best[a]){double tt=best[a];best[a]=best[b];best[b]=tt;}
      printf("%s p50 %.1f us  ", kind?"fp16":"fp32", best[it/2]);}
    printf("\n");}
}
