"""A literal second reading of VAD's PlanningMetric (metric_stp3.py) + VAD.compute_planner_metric_stp3, numpy for torch.
cv2.fillPoly -> vlp.eval.vad_metric.fill_poly (checked vs cv2 4.8.1); skimage.draw.polygon and its point test
transcribed here."""
import copy, numpy as np
from vlp.eval.vad_metric import fill_poly


def point_in_polygon(x, y, xp, yp):
    """skimage 0.19 `_shared/geometry.pxd` point_in_polygon, one point (its vertex / edge cases cannot occur for
    VAD's footprint, whose vertices lie off the pixel lattice)."""
    c = False
    j = len(xp) - 1
    for i in range(len(xp)):
        if ((yp[i] <= y < yp[j]) or (yp[j] <= y < yp[i])) and x < (xp[j] - xp[i]) * (y - yp[i]) / (yp[j] - yp[i]) + xp[i]:
            c = not c
        j = i
    return c

ego_width, ego_length = 1.85, 4.084
class PM:
    def __init__(self):
        X=[-50.0,50.0,0.5]; Y=[-50.0,50.0,0.5]; Z=[-10.0,10.0,20.0]
        self.dx = np.array([r[2] for r in (X,Y,Z)], np.float32)[:2]
        self.bx = np.array([r[0]+r[2]/2.0 for r in (X,Y,Z)], np.float32)[:2]
        self.bev_resolution = np.array([r[2] for r in (X,Y,Z)], np.float32)
        self.bev_start_position = np.array([r[0]+r[2]/2.0 for r in (X,Y,Z)], np.float32)
        self.bev_dimension = np.array([(r[1]-r[0])/r[2] for r in (X,Y,Z)], np.int64)
        self.W, self.H = ego_width, ego_length
        self.category_index = {'human':[2,3,4,5,6,7,8], 'vehicle':[14,15,16,17,18,19,20,21,22,23]}
    def get_birds_eye_view_label(self, boxes, feats):
        T=6
        seg=np.zeros((T,200,200)); ped=np.zeros((T,200,200))
        n=feats.shape[1]
        boxes=boxes.copy(); feats=feats.copy()
        fut=feats[..., :T*2].reshape(-1,6,2); mask=feats[..., T*2:T*3].reshape(-1,6)
        fyaw=feats[..., T*3+10:T*4+10].reshape(-1,6,1)
        fut=np.cumsum(fut,axis=1); fyaw=np.cumsum(fyaw,axis=1)
        boxes[:,6:7] = -1*(boxes[:,6:7] + np.pi/2)
        fut = fut + boxes[:, np.newaxis, 0:2]
        fyaw = fyaw + boxes[:, np.newaxis, 6:7]
        for t in range(T):
            for i in range(n):
                if mask[i][t] == 1:
                    ci=int(feats[0,i][27]); L,Wd=boxes[i][4], boxes[i][3]
                    param=[fut[i,t,0], fut[i,t,1], fyaw[i,t,0], L, Wd]
                    for key, img in (('vehicle', seg), ('human', ped)):
                        if ci in self.category_index[key]:
                            poly=self._poly(param)
                            r,c=fill_poly(poly,200,200); img[t][r,c]=1.0
        return seg, ped
    def _poly(self, param):
        lidar2cv_rot=np.array([[1,0],[0,-1]])
        x_a,y_a,yaw_a,L,Wd=param
        trans=np.array([[x_a,y_a]]).T
        rot=np.array([[np.cos(yaw_a),-np.sin(yaw_a)],[np.sin(yaw_a),np.cos(yaw_a)]])
        corner=np.array([[L/2,-L/2,-L/2,L/2],[Wd/2,Wd/2,-Wd/2,-Wd/2]])
        cl=np.matmul(rot,corner)+trans
        cv=(np.matmul(lidar2cv_rot,cl) - self.bev_start_position[:2,None] + self.bev_resolution[:2,None]/2.0).T / self.bev_resolution[:2]
        return np.round(cv).astype(np.int32)
    def polygon(self, r, c):
        minr=int(max(0,r.min())); maxr=int(np.ceil(r.max())); minc=int(max(0,c.min())); maxc=int(np.ceil(c.max()))
        rr,cc=[],[]
        for ri in range(minr,maxr+1):
            for ci in range(minc,maxc+1):
                if point_in_polygon(float(ci), float(ri), c.astype(np.float64), r.astype(np.float64)):
                    rr.append(ri); cc.append(ci)
        return np.array(rr,np.int64), np.array(cc,np.int64)
    def evaluate_single_coll(self, traj, seg):
        pts=np.array([[-self.H/2.+0.5,self.W/2.],[self.H/2.+0.5,self.W/2.],[self.H/2.+0.5,-self.W/2.],[-self.H/2.+0.5,-self.W/2.]])
        pts=(pts-self.bx)/(self.dx)
        pts[:,[0,1]]=pts[:,[1,0]]
        rr,cc=self.polygon(pts[:,1],pts[:,0])
        rc=np.concatenate([rr[:,None],cc[:,None]],axis=-1)
        nf=traj.shape[0]
        t_=traj.reshape(nf,1,2).copy()
        t_[:,:,[0,1]]=t_[:,:,[1,0]]
        t_=t_/self.dx
        t_=t_+rc
        r=(self.bev_dimension[0]-t_[:,:,0]).astype(np.int32); r=np.clip(r,0,199)
        c=t_[:,:,1].astype(np.int32); c=np.clip(c,0,199)
        return np.array([np.any(seg[t, r[t], c[t]]) for t in range(nf)])
